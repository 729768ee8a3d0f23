"""The serial fault injector: the emulated pulser-receiver is reached as socket://, so
its faults (late, garbled or missing replies) are the TCP proxy's, in front of it."""

from __future__ import annotations

from fakes.tcp_proxy import Faults, FaultyTcpProxy


class FlakySerial(FaultyTcpProxy):
    """A pyserial socket:// endpoint whose replies come late, garbled or not at all."""

    @property
    def url(self) -> str:
        return f"socket://127.0.0.1:{self.port}"

    def late(self, delay_s: float) -> None:
        self.faults = Faults(delay_s=delay_s)

    def garbled(self, probability: float) -> None:
        self.faults = Faults(corrupt_probability=probability)

    def silent(self) -> None:
        self.faults = Faults(blackhole=True)

    def healthy(self) -> None:
        self.faults = Faults()
