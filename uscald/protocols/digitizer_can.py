"""The digitizer's CAN frames (drivers/pulser/digitizer.dbc), read with cantools. Pure.

Choices are decoded as raw numbers and mapped to our own enums: cantools returns
NamedSignalValue objects for choice signals, which are not plain strings and compare
unequal to them, a trap for every `== "ECHO"`.
"""

from __future__ import annotations

import struct
from collections.abc import Mapping
from dataclasses import dataclass
from enum import IntEnum
from functools import cache, lru_cache

import cantools

from uscald.config import driver_file

SAMPLE_RATE_HZ = 100e6
ISOTP_TX_ID = 0x701  # host -> digitizer (flow control), node 1
ISOTP_RX_ID = 0x781  # digitizer -> host (A-scans), node 1
# Node n's ids: the DBC's (node 1's) + NODE_STRIDE x (n - 1) (DIGITIZER.md, Node and session)
NODES = range(1, 9)
NODE_STRIDE = 0x10
SESSIONS = range(1, 256)  # 8 bits; 0 is no session
ASCAN_HEADER = struct.Struct("<IHfBx")  # counter, samples, t0 (ns), session, reserved


class GateStatus(IntEnum):
    NO_ECHO = 0
    ECHO = 1
    SATURATED = 2
    GATE_ERROR = 3


class Command(IntEnum):
    STOP = 0
    ACQUIRE = 1
    SEND_ASCAN = 2
    ACQUIRE_STAMPED = 3  # DBC 1.2: ACQUIRE, each GateResult followed by its GateStamp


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


def check_node(node: int) -> int:
    if node not in NODES:
        raise ValueError(f"digitizer node {node!r}: must be {NODES.start}..{NODES.stop - 1}")
    return node


def check_session(session: int) -> int:
    if session not in SESSIONS:
        raise ValueError(f"digitizer session {session!r}: must be "
                         f"{SESSIONS.start}..{SESSIONS.stop - 1}")
    return session


def frame_id(name: str, node: int = 1) -> int:
    """The id of frame `name` at digitizer node `node`."""
    return int(message(name).frame_id) + NODE_STRIDE * (check_node(node) - 1)


def isotp_ids(node: int = 1) -> tuple[int, int]:
    """(host's flow control, digitizer's A-scan) ISO-TP ids at `node`."""
    k = NODE_STRIDE * (check_node(node) - 1)
    return ISOTP_TX_ID + k, ISOTP_RX_ID + k


@cache
def protocol_ids() -> dict[int, tuple[str, int]]:
    """Every id the protocol uses, at every node: id -> (frame name, node)."""
    out: dict[int, tuple[str, int]] = {}
    for n in NODES:
        for name in ("GateResult", "GateStamp", "SyncStamp", "GateConfig", "GateConfigAck",
                     "Control"):
            out[frame_id(name, n)] = (name, n)
        tx, rx = isotp_ids(n)
        out[tx], out[rx] = ("IsoTpFlowControl", n), ("IsoTpAscan", n)
    return out


@dataclass(frozen=True)
class GateResult:
    pulse_counter: int
    amplitude_pct: float
    time_of_flight_ns: float
    status: GateStatus
    session: int = 0  # of the ACQUIRE that started the burst

    def encode(self) -> bytes:
        m = message("GateResult")
        return bytes(m.encode({"PulseCounter": self.pulse_counter,
                               "Amplitude": self.amplitude_pct,
                               "TimeOfFlight": self.time_of_flight_ns,
                               "GateStatus": int(self.status), "Session": self.session}))

    @classmethod
    def decode(cls, data: bytes) -> GateResult:
        d = _decode("GateResult", data)
        return cls(int(d["PulseCounter"]), float(d["Amplitude"]), float(d["TimeOfFlight"]),
                   GateStatus(int(d["GateStatus"])), int(d["Session"]))


@dataclass(frozen=True)
class GateStamp:
    """A pulse's firing time on the digitizer's clock (ACQUIRE_STAMPED; DIGITIZER.md,
    Time): 32-bit microseconds."""

    pulse_counter: int
    fire_us: int
    session: int = 0

    def encode(self) -> bytes:
        return bytes(message("GateStamp").encode({"PulseCounter": self.pulse_counter,
                                                  "FireTime": self.fire_us,
                                                  "Session": self.session}))

    @classmethod
    def decode(cls, data: bytes) -> GateStamp:
        d = _decode("GateStamp", data)
        return cls(int(d["PulseCounter"]), int(d["FireTime"]), int(d["Session"]))


@dataclass(frozen=True)
class SyncStamp:
    """A rising edge of the SYNC input, on the digitizer's clock (DIGITIZER.md, Time)."""

    edge_counter: int
    edge_us: int
    session: int = 0  # the session in force (0: none)

    def encode(self) -> bytes:
        return bytes(message("SyncStamp").encode({"EdgeCounter": self.edge_counter,
                                                  "EdgeTime": self.edge_us,
                                                  "Session": self.session}))

    @classmethod
    def decode(cls, data: bytes) -> SyncStamp:
        d = _decode("SyncStamp", data)
        return cls(int(d["EdgeCounter"]), int(d["EdgeTime"]), int(d["Session"]))


@dataclass(frozen=True)
class GateConfig:
    start_ns: float
    width_ns: float
    threshold_pct: float
    averaging: int

    def encode(self, session: int = 0) -> bytes:
        """The frame of this configuration, sent in `session` (the values alone are the
        configuration: the session travels beside them)."""
        m = message("GateConfig")
        return bytes(m.encode({"GateStart": self.start_ns, "GateWidth": self.width_ns,
                               "Threshold": self.threshold_pct, "Averaging": self.averaging,
                               "Session": session}))

    @classmethod
    def decode(cls, data: bytes) -> GateConfig:
        return cls.decode_frame(data)[0]

    @classmethod
    def decode_frame(cls, data: bytes) -> tuple[GateConfig, int]:
        """The configuration and the session it was sent in."""
        d = _decode("GateConfig", data)
        return (cls(float(d["GateStart"]), float(d["GateWidth"]), float(d["Threshold"]),
                    int(d["Averaging"])), int(d["Session"]))


@dataclass(frozen=True)
class GateConfigAck:
    status: AckStatus
    applied: GateConfig
    session: int = 0  # of the GateConfig answered

    def encode(self) -> bytes:
        m = message("GateConfigAck")
        a = self.applied
        return bytes(m.encode({"AckStatus": int(self.status), "AppliedGateStart": a.start_ns,
                               "AppliedGateWidth": a.width_ns,
                               "AppliedThreshold": a.threshold_pct,
                               "AppliedAveraging": a.averaging, "Session": self.session}))

    @classmethod
    def decode(cls, data: bytes) -> GateConfigAck:
        d = _decode("GateConfigAck", data)
        return cls(AckStatus(int(d["AckStatus"])),
                   GateConfig(float(d["AppliedGateStart"]), float(d["AppliedGateWidth"]),
                              float(d["AppliedThreshold"]), int(d["AppliedAveraging"])),
                   int(d["Session"]))


@dataclass(frozen=True)
class Control:
    command: Command
    count: int = 0
    session: int = 0

    def encode(self) -> bytes:
        m = message("Control")
        return bytes(m.encode({"Command": int(self.command), "Count": self.count,
                               "Session": self.session}))

    @classmethod
    def decode(cls, data: bytes) -> Control:
        d = _decode("Control", data)
        return cls(Command(int(d["Command"])), int(d["Count"]), int(d["Session"]))


@dataclass(frozen=True)
class AscanHeader:
    """The A-scan message's header (DIGITIZER.md, A-scan over ISO-TP)."""

    pulse_counter: int
    samples: int
    first_sample_ns: float
    session: int

    def encode(self) -> bytes:
        return ASCAN_HEADER.pack(self.pulse_counter, self.samples, self.first_sample_ns,
                                 self.session)

    @classmethod
    def decode(cls, payload: bytes | bytearray) -> AscanHeader:
        c, n, t0, s = ASCAN_HEADER.unpack_from(payload)
        return cls(int(c), int(n), float(t0), int(s))
