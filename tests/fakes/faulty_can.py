"""A CAN relay between two python-can virtual channels that drops frames, repeats them
(repeated pulse counters), raises error frames and goes bus-off. Seeded."""

from __future__ import annotations

import random
import threading

import can


class FaultyCanRelay:
    def __init__(self, device_channel: str, host_channel: str, seed: int = 0) -> None:
        self.device_side = can.Bus(interface="virtual", channel=device_channel)
        self.host_side = can.Bus(interface="virtual", channel=host_channel)
        self.rng = random.Random(seed)
        self.drop_probability = 0.0
        self.repeat_probability = 0.0
        self.bus_off = False
        self.dropped = 0
        self.repeated = 0
        self._lock = threading.Lock()
        self._notifiers = [
            can.Notifier(self.device_side, [self._to_host], timeout=0.05),
            can.Notifier(self.host_side, [self._to_device], timeout=0.05),
        ]

    def _to_host(self, msg: can.Message) -> None:
        with self._lock:
            if self.bus_off:
                return
            if self.rng.random() < self.drop_probability:
                self.dropped += 1
                return
            self.host_side.send(msg)
            if self.rng.random() < self.repeat_probability:
                self.repeated += 1
                self.host_side.send(msg)

    def _to_device(self, msg: can.Message) -> None:
        if not self.bus_off:
            self.device_side.send(msg)

    def error_frames(self, n: int) -> None:
        for _ in range(n):
            self.host_side.send(can.Message(is_error_frame=True, arbitration_id=0, data=b""))

    def go_bus_off(self) -> None:
        """Nothing passes any more, after one last error frame, as a controller going
        bus-off looks from the other nodes."""
        self.error_frames(1)
        self.bus_off = True

    def close(self) -> None:
        for n in self._notifiers:
            n.stop(timeout=0.2)
        self.device_side.shutdown()
        self.host_side.shutdown()
