"""The digitizer's CAN frames (drivers/pulser/digitizer.dbc), read with cantools. Pure.

Choices are decoded as raw numbers and mapped to our own enums: cantools returns
NamedSignalValue objects for choice signals, which are not plain strings and compare
unequal to them, a trap for every `== "ECHO"`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from enum import IntEnum
from functools import cache, lru_cache

import cantools

from uscald.config import driver_file

SAMPLE_RATE_HZ = 100e6
ISOTP_TX_ID = 0x701  # host -> digitizer (flow control)
ISOTP_RX_ID = 0x781  # digitizer -> host (A-scans)


class GateStatus(IntEnum):
    NO_ECHO = 0
    ECHO = 1
    SATURATED = 2
    GATE_ERROR = 3


class Command(IntEnum):
    STOP = 0
    ACQUIRE = 1
    SEND_ASCAN = 2


class AckStatus(IntEnum):
    OK = 0
    BAD_VALUE = 1
    BUSY = 2


@lru_cache(maxsize=1)
def database() -> cantools.database.can.Database:
    db = cantools.database.load_file(str(driver_file("pulser", "digitizer.dbc")))
    assert isinstance(db, cantools.database.can.Database)
    return db


@cache
def message(name: str) -> cantools.database.can.Message:
    return database().get_message_by_name(name)


def _decode(name: str, data: bytes) -> Mapping[str, float]:
    """Signals of one frame as plain numbers (choices raw, scaling applied)."""
    d = message(name).decode(data, decode_choices=False, scaling=True)
    if not isinstance(d, Mapping):
        raise ValueError(f"{name}: not a plain message")
    return d  # type: ignore[return-value]  # numbers only, with decode_choices=False


def frame_id(name: str) -> int:
    return int(message(name).frame_id)


@dataclass(frozen=True)
class GateResult:
    pulse_counter: int
    amplitude_pct: float
    time_of_flight_ns: float
    status: GateStatus

    def encode(self) -> bytes:
        m = message("GateResult")
        return bytes(m.encode({"PulseCounter": self.pulse_counter,
                               "Amplitude": self.amplitude_pct,
                               "TimeOfFlight": self.time_of_flight_ns,
                               "GateStatus": int(self.status)}))

    @classmethod
    def decode(cls, data: bytes) -> GateResult:
        d = _decode("GateResult", data)
        return cls(int(d["PulseCounter"]), float(d["Amplitude"]), float(d["TimeOfFlight"]),
                   GateStatus(int(d["GateStatus"])))


@dataclass(frozen=True)
class GateConfig:
    start_ns: float
    width_ns: float
    threshold_pct: float
    averaging: int

    def encode(self) -> bytes:
        m = message("GateConfig")
        return bytes(m.encode({"GateStart": self.start_ns, "GateWidth": self.width_ns,
                               "Threshold": self.threshold_pct, "Averaging": self.averaging}))

    @classmethod
    def decode(cls, data: bytes) -> GateConfig:
        d = _decode("GateConfig", data)
        return cls(float(d["GateStart"]), float(d["GateWidth"]), float(d["Threshold"]),
                   int(d["Averaging"]))


@dataclass(frozen=True)
class GateConfigAck:
    status: AckStatus
    applied: GateConfig

    def encode(self) -> bytes:
        m = message("GateConfigAck")
        a = self.applied
        return bytes(m.encode({"AckStatus": int(self.status), "AppliedGateStart": a.start_ns,
                               "AppliedGateWidth": a.width_ns,
                               "AppliedThreshold": a.threshold_pct,
                               "AppliedAveraging": a.averaging}))

    @classmethod
    def decode(cls, data: bytes) -> GateConfigAck:
        d = _decode("GateConfigAck", data)
        return cls(AckStatus(int(d["AckStatus"])),
                   GateConfig(float(d["AppliedGateStart"]), float(d["AppliedGateWidth"]),
                              float(d["AppliedThreshold"]), int(d["AppliedAveraging"])))


@dataclass(frozen=True)
class Control:
    command: Command
    count: int = 0

    def encode(self) -> bytes:
        m = message("Control")
        return bytes(m.encode({"Command": int(self.command), "Count": self.count}))

    @classmethod
    def decode(cls, data: bytes) -> Control:
        d = _decode("Control", data)
        return cls(Command(int(d["Command"])), int(d["Count"]))
