"""Round trips of the pulser's and the digitizer's messages, and garbage rejected."""

from __future__ import annotations

import contextlib
from decimal import Decimal

import pytest
from hypothesis import given
from hypothesis import strategies as st

from uscald.protocols.digitizer_can import (
    AckStatus,
    Command,
    Control,
    GateConfig,
    GateConfigAck,
    GateResult,
    GateStamp,
    GateStatus,
    SyncStamp,
)
from uscald.protocols.pulser_ascii import (
    SETTINGS,
    PulserReplyError,
    parse_ack,
    parse_query_reply,
)


@st.composite
def setting_values(draw: st.DrawFn) -> tuple[str, str]:
    mn = draw(st.sampled_from(sorted(SETTINGS)))
    s = SETTINGS[mn]
    if s.choices:
        return mn, draw(st.sampled_from(s.choices))
    assert s.lo is not None and s.hi is not None and s.step is not None
    k = draw(st.integers(0, int((s.hi - s.lo) / s.step)))
    return mn, str((s.lo + k * s.step).quantize(s.step))


@given(setting_values())
def test_pulser_query_reply_round_trip(mv: tuple[str, str]) -> None:
    mn, v = mv
    assert parse_query_reply(mn, SETTINGS[mn].query_reply(v)) == v
    assert SETTINGS[mn].parse_value(v) == v


@given(st.text(max_size=40))
def test_pulser_garbage_replies_rejected(line: str) -> None:
    try:
        code = parse_ack(line)
        assert line in ("OK", "ER 1", "ER 2", "ER 3") and code in (0, 1, 2, 3)
    except PulserReplyError:
        pass
    for mn in SETTINGS:
        try:
            v = parse_query_reply(mn, line)
            assert SETTINGS[mn].parse_value(v) == v
        except PulserReplyError:
            pass


def test_pulser_off_step_is_refused_not_rounded() -> None:
    with pytest.raises(ValueError, match=r"steps of 0\.5"):
        SETTINGS["GN"].parse_value("32.3")
    assert SETTINGS["GN"].parse_value(str(Decimal("32"))) == "32.0"


@given(st.integers(0, 65535), st.integers(0, 4095), st.integers(0, 2**24 - 1),
       st.sampled_from(list(GateStatus)), st.integers(0, 255))
def test_gate_result_round_trip(counter: int, amp: int, tof: int, status: GateStatus,
                                session: int) -> None:
    g = GateResult(counter, amp * 0.025, tof * 0.0390625, status, session)
    assert GateResult.decode(g.encode()) == g
    assert g.encode()[7] == session  # the session's byte (DIGITIZER.md)


@given(st.integers(0, 65535), st.integers(1, 65535), st.integers(0, 200), st.integers(1, 64),
       st.sampled_from(list(AckStatus)), st.integers(0, 255))
def test_gate_config_and_ack_round_trip(start: int, width: int, thr: int, avg: int,
                                        ack: AckStatus, session: int) -> None:
    cfg = GateConfig(start * 10.0, width * 10.0, thr * 0.5, avg)
    assert GateConfig.decode_frame(cfg.encode(session)) == (cfg, session)
    a = GateConfigAck(ack, cfg, session)
    assert GateConfigAck.decode(a.encode()) == a


@given(st.sampled_from(list(Command)), st.integers(0, 65535), st.integers(0, 255))
def test_control_round_trip(cmd: Command, count: int, session: int) -> None:
    c = Control(cmd, count, session)
    assert Control.decode(c.encode()) == c


@given(st.integers(0, 65535), st.integers(0, 2**32 - 1), st.integers(0, 255))
def test_stamps_round_trip(counter: int, us: int, session: int) -> None:
    g = GateStamp(counter, us, session)
    assert GateStamp.decode(g.encode()) == g
    y = SyncStamp(counter, us, session)
    assert SyncStamp.decode(y.encode()) == y and y.encode()[7] == session


def test_node_ids_never_meet() -> None:
    """Node n's ids are node 1's + 0x10 x (n - 1): eight nodes, no id used twice, and
    within a node a GateResult wins arbitration over the answers."""
    from uscald.protocols.digitizer_can import NODES, frame_id, isotp_ids, protocol_ids

    ids = protocol_ids()
    assert len(ids) == 8 * len(NODES)
    for n in NODES:
        assert frame_id("GateResult", n) < min(frame_id("GateConfigAck", n), isotp_ids(n)[1])
        # a pulse's stamp follows its result; both win over the answers (DBC 1.2)
        assert frame_id("GateResult", n) < frame_id("GateStamp", n) < frame_id("SyncStamp", n)
        assert frame_id("SyncStamp", n) < frame_id("GateConfigAck", n)
    assert (frame_id("GateResult", 2), isotp_ids(8)) == (0x191, (0x771, 0x7F1))
    with pytest.raises(ValueError, match="node 9"):
        frame_id("GateResult", 9)


@given(st.binary(max_size=8))
def test_can_garbage_rejected_never_crashes(data: bytes) -> None:
    import cantools

    for cls in (GateResult, GateStamp, SyncStamp, GateConfig, GateConfigAck, Control):
        with contextlib.suppress(ValueError, cantools.database.DecodeError):
            cls.decode(data)
