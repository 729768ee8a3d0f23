"""ROS-Industrial simple_message framing and uscald's message set on it.

Pure codec: bytes in, messages out, no I/O. The wire format is specified in
drivers/staubli_val3/PROTOCOL.md; this module and the controller emulator both follow
that file. Summary:

    prefix   length      int32   bytes of header + body
    header   msg_type    int32
             comm_type   int32   1 TOPIC, 2 SERVICE_REQUEST, 3 SERVICE_REPLY
             reply_code  int32   0 INVALID (requests, topics), 1 SUCCESS, 2 FAILURE
    body     message specific

All fields little-endian, as the ROS-Industrial VAL3 driver sends them. The standard
JOINT_POSITION (10) and STATUS (13) topics stream on the state port (float32 radians,
ten joint slots) so that any simple_message client can follow the arm; uscald's own
requests and replies, in the freely assignable range 65100-65119, carry a request id
first and reals as float64 degrees (float32 resolves only 1.4e-5 deg near 180 deg,
coarser than the arm's encoders), and end with a CRC-32 of the header and the body
(simple_message has no checksum of its own; a corrupted reading must fail, never
pass). uscald's own state topics (USCALD_STATE, USCALD_SAMPLES) carry the same CRC.

Protocol 2.1 adds, without changing any 2.0 message: the USCALD_SAMPLES topic (the
joint setpoints of every receiver cycle, each with its cycle's tick on the controller's
clock, the sync pulse's last edge and a path's progress) and MOVE_PATH (a blended joint
path). A 2.0 client ignores the topic; a 2.1 client sends MOVE_PATH only to a 2.1
controller.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from enum import IntEnum

MAX_FRAME = 512  # bytes after the prefix; anything longer is garbage, not a message
# 2.0: CRC on uscald bodies, HEARTBEAT, USCALD_STATE, history; 2.1: USCALD_SAMPLES, MOVE_PATH
PROTOCOL_VERSION = (2, 1)
PATH_MAX_POINTS = 8  # MOVE_PATH's points (its body's fixed size: 412 bytes)
SAMPLES_PER_MESSAGE = 8  # USCALD_SAMPLES' sample slots
TICK_WRAP = 2**31  # USCALD_SAMPLES' ticks count 0 .. 2**31 - 1, then 0 again
CRC = struct.Struct("<i")


class CommType(IntEnum):
    INVALID = 0
    TOPIC = 1
    SERVICE_REQUEST = 2
    SERVICE_REPLY = 3


class ReplyCode(IntEnum):
    INVALID = 0
    SUCCESS = 1
    FAILURE = 2


class MsgType(IntEnum):
    PING = 1
    JOINT_POSITION = 10
    STATUS = 13
    VERSION = 65100
    READ_JOINTS = 65101
    MOVE_JOINTS = 65102
    ROTATE_TOOL = 65103
    STOP = 65104
    GET_STATUS = 65105
    READ_CORRECTION = 65106
    WRITE_CORRECTION = 65107
    ROLLBACK_CORRECTION = 65108
    PERSIST_CORRECTION = 65109
    SET_TOOL = 65110
    HEARTBEAT = 65111
    USCALD_STATE = 65112
    MOVE_PATH = 65113
    USCALD_SAMPLES = 65114


class Result(IntEnum):
    """Result of a uscald request, first field after the request id in every reply."""

    OK = 0
    UNKNOWN_REQUEST = 1
    BAD_REQUEST = 2
    OUT_OF_LIMITS = 3
    NOT_READY = 4
    MOTION_FAILED = 5
    STOPPED = 6
    VERSION_MISMATCH = 7
    CHECKSUM_MISMATCH = 8
    BUSY = 9
    NOTHING_TO_ROLL_BACK = 10
    NOT_REACHABLE = 11


class FramingError(ValueError):
    """The byte stream cannot be a simple_message stream (bad length): resynchronisation
    is impossible without markers, so the link must be dropped and reopened."""


class DecodeError(ValueError):
    """A frame whose body does not fit its message type."""


class CrcError(DecodeError):
    """A uscald body whose CRC does not match its header and body: corrupted in transit."""


@dataclass(frozen=True)
class Frame:
    msg_type: int
    comm_type: int
    reply_code: int
    body: bytes

    def encode(self) -> bytes:
        return struct.pack("<4i", 12 + len(self.body), self.msg_type, self.comm_type,
                           self.reply_code) + self.body


class FrameDecoder:
    """Incremental: feed it whatever the socket gave, get whole frames back."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> Iterator[Frame]:
        self._buf += data
        while len(self._buf) >= 4:
            (length,) = struct.unpack_from("<i", self._buf, 0)
            if length < 12 or length > MAX_FRAME:
                bad = bytes(self._buf[:4])
                self._buf.clear()
                raise FramingError(
                    f"frame length {length} (bytes {bad.hex()}) is not 12..{MAX_FRAME}")
            if len(self._buf) < 4 + length:
                return
            msg_type, comm, reply = struct.unpack_from("<3i", self._buf, 4)
            body = bytes(self._buf[16 : 4 + length])
            del self._buf[: 4 + length]
            yield Frame(msg_type, comm, reply, body)

    @property
    def pending(self) -> int:
        return len(self._buf)


# --------------------------------------------------------------- bodies
def _signed(crc: int) -> int:
    return crc - (1 << 32) if crc >= 1 << 31 else crc


def checksum(values_deg: tuple[float, ...]) -> int:
    """CRC-32 of the six float64 values, little-endian, as a signed int32."""
    return _signed(zlib.crc32(struct.pack("<6d", *values_deg)))


def frame_crc(msg_type: int, comm_type: int, reply_code: int, body: bytes) -> int:
    """CRC-32 (zlib) of the 12 header bytes and the body before the CRC, as int32."""
    return _signed(zlib.crc32(struct.pack("<3i", msg_type, comm_type, reply_code) + body))


def sealed(msg_type: int, comm_type: int, reply_code: int, body: bytes) -> Frame:
    """A frame whose body ends with its CRC."""
    crc = frame_crc(msg_type, comm_type, reply_code, body)
    return Frame(msg_type, comm_type, reply_code, body + CRC.pack(crc))


def unseal(frame: Frame, what: str) -> bytes:
    """The body without its CRC; CrcError if the CRC does not match."""
    if len(frame.body) < CRC.size:
        raise DecodeError(f"{what}: body of {len(frame.body)} bytes has no CRC")
    body = frame.body[: -CRC.size]
    (got,) = CRC.unpack(frame.body[-CRC.size :])
    want = frame_crc(frame.msg_type, frame.comm_type, frame.reply_code, body)
    if got != want:
        raise CrcError(f"{what}: CRC {got & 0xFFFFFFFF:08x} does not match the frame "
                       f"({want & 0xFFFFFFFF:08x}): corrupted")
    return body


@dataclass(frozen=True)
class JointPosition:
    """Standard JOINT_POSITION topic: float32 radians, ten slots."""

    joints_rad: tuple[float, ...]
    sequence: int = 0
    FORMAT = struct.Struct("<i10f")

    def frame(self) -> Frame:
        j = list(self.joints_rad) + [0.0] * (10 - len(self.joints_rad))
        return Frame(MsgType.JOINT_POSITION, CommType.TOPIC, ReplyCode.INVALID,
                     self.FORMAT.pack(self.sequence, *j))

    @classmethod
    def parse(cls, body: bytes) -> JointPosition:
        v = _unpack(cls.FORMAT, body, "JOINT_POSITION")
        return cls(tuple(float(x) for x in v[1:7]), int(v[0]))


@dataclass(frozen=True)
class RobotStatus:
    """Standard STATUS topic (tri-states: -1 unknown, 0 off, 1 on; mode 1 manual, 2 auto)."""

    drives_powered: int
    e_stopped: int
    error_code: int
    in_error: int
    in_motion: int
    mode: int
    motion_possible: int
    FORMAT = struct.Struct("<7i")

    def frame(self, comm: int = CommType.TOPIC, reply: int = ReplyCode.INVALID) -> Frame:
        return Frame(MsgType.STATUS, comm, reply, self.FORMAT.pack(*self.values()))

    def values(self) -> tuple[int, ...]:
        return (self.drives_powered, self.e_stopped, self.error_code, self.in_error,
                self.in_motion, self.mode, self.motion_possible)

    @classmethod
    def parse(cls, body: bytes) -> RobotStatus:
        return cls(*(int(x) for x in _unpack(cls.FORMAT, body, "STATUS")))


@dataclass(frozen=True)
class UscaldState:
    """uscald's state topic (USCALD_STATE): sequence, the corrected joints (float64 deg)
    and the seven STATUS fields, sealed with the CRC. The daemon follows the arm on
    this topic only; the standard topics stay for other simple_message clients."""

    sequence: int
    joints_deg: tuple[float, ...]
    status: RobotStatus
    FORMAT = struct.Struct("<i6d7i")

    def frame(self) -> Frame:
        return sealed(MsgType.USCALD_STATE, CommType.TOPIC, ReplyCode.INVALID,
                      self.FORMAT.pack(self.sequence, *self.joints_deg, *self.status.values()))

    @classmethod
    def parse(cls, frame: Frame) -> UscaldState:
        v = _open(cls.FORMAT, frame, "USCALD_STATE")
        return cls(int(v[0]), tuple(float(x) for x in v[1:7]),
                   RobotStatus(*(int(x) for x in v[7:14])))


@dataclass(frozen=True)
class UscaldSamples:
    """uscald's sample topic (USCALD_SAMPLES, protocol 2.1; PROTOCOL.md, Time): the
    corrected joint setpoints (float64 deg) of up to 8 receiver cycles, each with its
    `tick` (the cycle's index on the controller's clock, in units of `cycle_us`); the
    last sync edge (`sync_count` edges raised, modulo 65536, the last one in cycle
    `sync_tick`); the
    request id of the last MOVE_PATH accepted (0: none) and the index of the last of its
    points reached (-1: none yet). Sealed with the CRC."""

    sequence: int
    cycle_us: int
    path_id: int
    path_reached: int
    sync_count: int
    sync_tick: int
    samples: tuple[tuple[int, tuple[float, ...]], ...]  # (tick, joints_deg[6]), oldest first
    HEAD = struct.Struct("<7i")
    SAMPLE = struct.Struct("<i6d")
    SIZE = HEAD.size + SAMPLES_PER_MESSAGE * SAMPLE.size

    def frame(self) -> Frame:
        if len(self.samples) > SAMPLES_PER_MESSAGE:
            raise ValueError(f"USCALD_SAMPLES: {len(self.samples)} samples, at most "
                             f"{SAMPLES_PER_MESSAGE}")
        body = self.HEAD.pack(self.sequence, self.cycle_us, self.path_id, self.path_reached,
                              self.sync_count, self.sync_tick, len(self.samples))
        body += b"".join(self.SAMPLE.pack(t, *q) for t, q in self.samples)
        body += bytes(self.SAMPLE.size * (SAMPLES_PER_MESSAGE - len(self.samples)))
        return sealed(MsgType.USCALD_SAMPLES, CommType.TOPIC, ReplyCode.INVALID, body)

    @classmethod
    def parse(cls, frame: Frame) -> UscaldSamples:
        if len(frame.body) != cls.SIZE + CRC.size:
            raise DecodeError(f"USCALD_SAMPLES: body of {len(frame.body)} bytes, expected "
                              f"{cls.SIZE + CRC.size}")
        body = unseal(frame, "USCALD_SAMPLES")
        seq, cyc, pid, reached, n_sync, sync_tick, n = cls.HEAD.unpack_from(body)
        if not 0 <= n <= SAMPLES_PER_MESSAGE or cyc <= 0:
            raise DecodeError(f"USCALD_SAMPLES: {n} samples, cycle {cyc} us")
        out = []
        for i in range(n):
            v = cls.SAMPLE.unpack_from(body, cls.HEAD.size + i * cls.SAMPLE.size)
            out.append((int(v[0]), tuple(float(x) for x in v[1:])))
        return cls(int(seq), int(cyc), int(pid), int(reached), int(n_sync), int(sync_tick),
                   tuple(out))


# Request and reply bodies of uscald's own messages: (request struct, reply struct),
# both without the CRC that ends every body on the wire (4 bytes more each).
# Every body starts with the int32 request id; every reply then has the int32 Result.
LAYOUTS: dict[MsgType, tuple[struct.Struct, struct.Struct]] = {
    MsgType.VERSION: (struct.Struct("<i2i"), struct.Struct("<ii4i")),
    MsgType.READ_JOINTS: (struct.Struct("<i"), struct.Struct("<ii6d")),
    MsgType.MOVE_JOINTS: (struct.Struct("<id6d"), struct.Struct("<ii6d")),
    MsgType.ROTATE_TOOL: (struct.Struct("<id3d"), struct.Struct("<ii6d")),
    MsgType.STOP: (struct.Struct("<i"), struct.Struct("<ii")),
    MsgType.GET_STATUS: (struct.Struct("<i"), struct.Struct("<ii7i")),
    MsgType.READ_CORRECTION: (struct.Struct("<i"), struct.Struct("<iiiii6d")),
    MsgType.WRITE_CORRECTION: (struct.Struct("<iii6d"), struct.Struct("<iiiii6d")),
    MsgType.ROLLBACK_CORRECTION: (struct.Struct("<iii"), struct.Struct("<iiiii6d")),
    MsgType.PERSIST_CORRECTION: (struct.Struct("<ii"), struct.Struct("<iiiii6d")),
    MsgType.SET_TOOL: (struct.Struct("<i6d"), struct.Struct("<ii")),
    MsgType.HEARTBEAT: (struct.Struct("<i"), struct.Struct("<ii")),
    # speed_pct, blend_mm, count, then PATH_MAX_POINTS x 6 joints (unused slots 0);
    # reply: the point (the last reached, or the first refused; -1 none), the reading
    MsgType.MOVE_PATH: (struct.Struct(f"<iddi{6 * PATH_MAX_POINTS}d"),
                        struct.Struct("<iii6d")),
}


def wire_sizes(mt: MsgType) -> tuple[int, int]:
    """Body bytes on the wire, request / reply, CRC included (PROTOCOL.md lists them)."""
    req, rep = LAYOUTS[mt]
    return req.size + CRC.size, rep.size + CRC.size


@dataclass(frozen=True)
class Request:
    msg_type: MsgType
    request_id: int
    fields: tuple[float | int, ...] = ()

    def frame(self) -> Frame:
        st = LAYOUTS[self.msg_type][0]
        return sealed(self.msg_type, CommType.SERVICE_REQUEST, ReplyCode.INVALID,
                      st.pack(self.request_id, *self.fields))

    @classmethod
    def parse(cls, frame: Frame) -> Request:
        mt = _known(frame.msg_type)
        v = _open(LAYOUTS[mt][0], frame, mt.name)
        return cls(mt, int(v[0]), tuple(v[1:]))


@dataclass(frozen=True)
class Reply:
    msg_type: MsgType
    request_id: int
    result: Result
    fields: tuple[float | int, ...] = field(default=())
    reply_code: ReplyCode = ReplyCode.SUCCESS

    def frame(self) -> Frame:
        st = LAYOUTS[self.msg_type][1]
        return sealed(self.msg_type, CommType.SERVICE_REPLY, self.reply_code,
                      st.pack(self.request_id, int(self.result), *self.fields))

    @classmethod
    def parse(cls, frame: Frame) -> Reply:
        mt = _known(frame.msg_type)
        v = _open(LAYOUTS[mt][1], frame, mt.name)
        try:
            result = Result(int(v[1]))
        except ValueError:
            raise DecodeError(f"{mt.name} reply: unknown result code {v[1]}") from None
        return cls(mt, int(v[0]), result, tuple(v[2:]), ReplyCode(frame.reply_code))


def _known(msg_type: int) -> MsgType:
    try:
        mt = MsgType(msg_type)
    except ValueError:
        raise DecodeError(f"unknown msg_type {msg_type}") from None
    if mt not in LAYOUTS:
        raise DecodeError(f"msg_type {mt.name} is not a uscald request/reply")
    return mt


def _unpack(st: struct.Struct, body: bytes, what: str) -> tuple[float | int, ...]:
    if len(body) != st.size:
        raise DecodeError(f"{what}: body of {len(body)} bytes, expected {st.size}")
    out: tuple[float | int, ...] = st.unpack(body)
    return out


def _open(st: struct.Struct, frame: Frame, what: str) -> tuple[float | int, ...]:
    """Size (CRC included), then CRC, then fields of a sealed body."""
    if len(frame.body) != st.size + CRC.size:
        raise DecodeError(f"{what}: body of {len(frame.body)} bytes, expected "
                          f"{st.size + CRC.size}")
    return _unpack(st, unseal(frame, what), what)
