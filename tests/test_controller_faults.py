"""Faults on the controller link, each swept over seeds or over every byte: corruption
never yields a wrong value, a lost state link is recovered, a silent link stops the arm,
a correction request cut anywhere is decided by read-back."""

from __future__ import annotations

import asyncio
import contextlib
from collections import Counter

import numpy as np
import pytest
from conftest import each_concurrently, eventually
from fakes.correction_faults import CorrectionTamperingProxy
from fakes.tcp_proxy import FaultyTcpProxy

from uscald.devices.controller import ControllerSettings, StaubliController
from uscald.errors import (
    CorrectionNotAppliedError,
    CorrectionVerifyError,
    RobotConnectionError,
    RobotError,
    RobotRejectedError,
    RobotTimeoutError,
)
from uscald.protocols.simple_message import Result, checksum
from uscald.sim.controller import ControllerEmulator
from uscald.sim.world import CellWorld

TYPED = (RobotConnectionError, RobotTimeoutError, RobotRejectedError)


# The wire speaks the controller's convention, the client the model's.
def model_reading(emu: ControllerEmulator) -> np.ndarray:
    return emu.conv.to_model(emu.reported_deg())


def held(emu: ControllerEmulator) -> tuple[float, ...]:
    """The emulator's correction in the model's convention, as the client reports it."""
    return tuple(float(v) for v in emu.conv.delta_to_model(emu.correction))


async def rig(robot, cell, seed: int = 1, time_scale: float = 0.0,  # type: ignore[no-untyped-def]
              proxy_motion: bool = True, proxy_state: bool = False, connect: bool = True,
              **settings):
    world = CellWorld.build(robot, cell, seed=seed, time_scale=time_scale)
    emu = ControllerEmulator(world)
    mport, sport = await emu.start()
    pm = ps = None
    if proxy_motion:
        pm = FaultyTcpProxy("127.0.0.1", mport, seed=seed)
        mport = await pm.start()
    if proxy_state:
        ps = FaultyTcpProxy("127.0.0.1", sport, seed=seed + 1000)
        sport = await ps.start()
    s = ControllerSettings(motion_port=mport, state_port=sport, speed_cap_pct=50.0,
                           reconnect_window_s=1.0, **settings)
    client = StaubliController(robot, s)
    if connect:
        await client.connect()
        await asyncio.sleep(0.05)
    return world, emu, client, pm, ps


async def teardown(emu, client, *proxies) -> None:  # type: ignore[no-untyped-def]
    await client.close()
    for p in proxies:
        if p is not None:
            await p.close()
    await emu.close()


async def test_corruption_on_the_motion_link_never_gives_a_wrong_value(robot, cell) -> None:  # type: ignore[no-untyped-def]
    """1 % of the bytes flipped, both ways, 20 seeds: every joint reading and every
    correction the client accepts is the controller's; every failure is typed."""
    tally: Counter[str] = Counter()

    async def one(seed: int) -> None:
        world, emu, client, pm, _ = await rig(robot, cell, seed=seed, connect=False,
                                              request_timeout_s=0.1)
        assert pm is not None
        pm.faults.corrupt_probability = 0.01
        pm.faults.corrupt_upstream = True
        try:
            for i in range(12):
                try:
                    if i % 2 == 0:
                        q = await client.read_joints()
                        ok = np.array_equal(q, model_reading(emu))
                        tally["joints accepted" if ok else "joints WRONG"] += 1
                    else:
                        c = await client.read_correction()
                        ok = (c.version, c.controller_deg, c.values_deg, c.checksum) == (
                            emu.version, tuple(emu.correction), held(emu),
                            checksum(tuple(emu.correction)))
                        tally["corrections accepted" if ok else "corrections WRONG"] += 1
                except TYPED as exc:
                    tally[type(exc).__name__] += 1
                except RobotError as exc:  # untyped: counted, then failed below
                    tally[f"untyped {type(exc).__name__}"] += 1
        finally:
            await teardown(emu, client, pm)

    await each_concurrently(range(20), one)
    print("\n1 % per-byte corruption, 20 seeds x 12 requests:", dict(sorted(tally.items())))
    assert tally["joints WRONG"] == 0 and tally["corrections WRONG"] == 0
    assert not [k for k in tally if k.startswith("untyped")]
    assert tally["joints accepted"] > 0 and tally["corrections accepted"] > 0
    assert tally["RobotConnectionError"] + tally["RobotTimeoutError"] > 0


async def test_dropped_replies_fail_typed_never_a_wrong_value(robot, cell) -> None:  # type: ignore[no-untyped-def]
    """The proxy's chunk drops (controller -> client), 20 seeds: a lost reply is a
    RobotTimeoutError, the next request is answered correctly."""
    tally: Counter[str] = Counter()
    for seed in range(20):
        world, emu, client, pm, _ = await rig(robot, cell, seed=seed, request_timeout_s=0.1)
        assert pm is not None
        pm.faults.drop_probability = 0.2
        try:
            for _ in range(10):
                try:
                    q = await client.read_joints()
                    tally["ok" if np.array_equal(q, model_reading(emu)) else "WRONG"] += 1
                except TYPED as exc:
                    tally[type(exc).__name__] += 1
        finally:
            await teardown(emu, client, pm)
    print("\n20 % chunk drops, 20 seeds x 10 reads:", dict(sorted(tally.items())))
    assert tally["WRONG"] == 0 and tally["ok"] > 0 and tally["RobotTimeoutError"] > 0
    assert set(tally) <= {"ok", "RobotTimeoutError", "RobotConnectionError"}


async def test_corrupted_state_stream_never_gives_a_wrong_reading(robot, cell) -> None:  # type: ignore[no-untyped-def]
    """1 % corruption on the state port, 20 seeds: `joints_deg` only ever holds the
    controller's reading; corrupted messages are counted, a garbled stream is dropped
    and the next call reconnects it."""
    wrong = seen = 0
    garbage = 0
    for seed in range(20):
        world, emu, client, _, ps = await rig(robot, cell, seed=seed, proxy_motion=False,
                                              proxy_state=True)
        assert ps is not None
        ps.faults.corrupt_probability = 0.01
        truth = model_reading(emu)
        try:
            for i in range(150):
                await asyncio.sleep(0.002)
                q = client.joints_deg
                if q is not None:
                    seen += 1
                    wrong += int(not np.allclose(q, truth, atol=1e-4, rtol=0))
                if i % 50 == 49:
                    with contextlib.suppress(*TYPED):
                        await client.get_status()  # reconnects a dropped state link
            garbage += client.counters.garbage
        finally:
            await teardown(emu, client, ps)
    print(f"\nstate port, 1 % corruption, 20 seeds: {seen} samples of joints_deg, "
          f"{wrong} wrong, {garbage} corrupted messages refused")
    assert wrong == 0 and seen > 0 and garbage > 0


async def test_a_lost_state_link_is_recovered(robot, cell) -> None:  # type: ignore[no-untyped-def]
    """Cut the state link (only it) again and again: each time `connected` goes false
    and the next move reconnects both links and succeeds, for the life of the client."""
    # the state stream's staleness (0.25 s) is not under test: a loaded machine must not
    # stop a move on it
    world, emu, client, _, ps = await rig(robot, cell, time_scale=1.0, proxy_motion=False,
                                          proxy_state=True, stale_after_s=10.0)
    assert ps is not None
    try:
        for _ in range(3):
            ps.cut()
            await eventually(lambda: not client.connected, "the cut seen by the client")
            # and by the controller: until then it refuses a new state client (one per
            # port), which the proxy has already accepted (formerly a 50 ms sleep covered it)
            await eventually(lambda: emu._state_writer is None, "the cut seen by the controller")
            target = world.arm.encoders_deg + np.array([0.5, 0, 0, 0, 0, 0])
            reached = await client.move_joints(target, 20.0)
            assert np.allclose(reached, target, atol=1e-9)
            # connected implies a state younger than stale_after_s (no ceiling of our own)
            assert client.connected
        assert client.counters.state_lost == 3 and client.counters.connects == 4
    finally:
        await teardown(emu, client, ps)


@pytest.mark.parametrize("seed", range(10))
async def test_callers_at_once_after_a_cut_share_one_reconnect(robot, cell, seed) -> None:  # type: ignore[no-untyped-def]
    """The motion link cut, then three requests at once (a run's and the daemon's link
    check, issue 20's soak): one reconnect serves them all. Formerly each caller
    connected on its own, closing the others' links on its way (the controller takes
    one client per port): the soak's run found no link for its whole 10 s budget, and
    reader tasks were left pending."""
    world, emu, client, pm, _ = await rig(robot, cell, seed=seed)
    assert pm is not None
    try:
        pm.cut()
        await eventually(lambda: not client.connected, "the cut seen by the client")
        connects = client.counters.connects
        await asyncio.gather(client.get_status(), client.read_joints(),
                             client.read_correction())
        assert client.counters.connects == connects + 1
        assert client.connected and len(client._tasks) == 2
        assert not [t for t in asyncio.all_tasks()
                    if "_read_" in repr(t.get_coro()) and t not in client._tasks]
    finally:
        await teardown(emu, client, pm)


@pytest.mark.parametrize("after_deg", [1.0, 5.0, 10.0])
async def test_a_silent_link_mid_move_stops_the_arm(robot, cell, after_deg) -> None:  # type: ignore[no-untyped-def]
    """Blackhole both ways, no FIN, once the arm has gone `after_deg` of a 40 deg move
    (about 4.5 s at 2.5 %): the controller's watchdog stops the arm, the client fails
    the move typed. States waited for, not wall-clock windows."""
    # the state stream's staleness (0.25 s) is not under test: a loaded machine must not
    # stop the move on it before the motion link is silenced
    world, emu, client, pm, _ = await rig(robot, cell, time_scale=1.0, stale_after_s=10.0)
    assert pm is not None
    try:
        start = world.arm.encoders_deg.copy()
        target = start + np.array([40.0, 0, 0, 0, 0, 0])
        move = asyncio.create_task(client.move_joints(target, 2.5))
        await eventually(lambda: world.arm.encoders_deg[0] - start[0] > after_deg,
                         f"the arm {after_deg} deg on its way")
        pm.faults.blackhole = True
        with pytest.raises(RobotTimeoutError, match="motion link silent"):
            await move
        await eventually(lambda: emu.watchdog_stops == 1, "the watchdog's stop")
        await eventually(lambda: not world.arm.moving, "the arm settled")
        stopped = world.arm.encoders_deg.copy()
        assert 0.0 < stopped[0] - start[0] < 40.0 - 1.0  # stopped well short of the target
        await asyncio.sleep(0.2)
        assert np.array_equal(world.arm.encoders_deg, stopped)
    finally:
        await teardown(emu, client, pm)


async def test_watchdog_stops_a_move_without_heartbeats_in_real_time(robot, cell) -> None:  # type: ignore[no-untyped-def]
    """A raw MOVE_JOINTS and then silence (a client that sends no heartbeat): the
    controller stops the arm after 0.5 s and replies STOPPED. With heartbeats (the
    real client) the same move completes."""
    from uscald.protocols.simple_message import MsgType, Result

    world, emu, client, _, _ = await rig(robot, cell, time_scale=1.0, proxy_motion=False)
    try:
        start = world.arm.encoders_deg.copy()
        target = start + np.array([30.0, 0, 0, 0, 0, 0])
        reply = await client._request(MsgType.MOVE_JOINTS, (10.0, *target), 5.0)
        assert reply.result == Result.STOPPED and emu.watchdog_stops == 1
        assert 0.0 < world.arm.encoders_deg[0] - start[0] < 30.0
        reached = await client.move_joints(target, 10.0)  # ~1.1 s, heartbeats every 0.1 s
        assert np.allclose(reached, target, atol=1e-9) and emu.watchdog_stops == 1
        assert client.counters.heartbeats >= 5
    finally:
        await teardown(emu, client)


async def test_no_spurious_watchdog_in_modelled_time_over_a_long_calibration(robot, cell) -> None:  # type: ignore[no-untyped-def]
    """Modelled clock: 100 moves and 1000 rotate_tool steps of 0.01 deg, as a
    calibration does: all complete, the watchdog never fires, no stop of any kind."""
    world, emu, client, _, _ = await rig(robot, cell, proxy_motion=False)
    try:
        home = world.arm.encoders_deg.copy()
        rng = np.random.default_rng(0)
        for _ in range(100):
            await client.move_joints(home + rng.uniform(-2.0, 2.0, 6), 20.0)
        for k in range(1000):
            axis = [0.0, 0.0, 0.0]
            axis[k % 2] = 0.01 if (k // 2) % 2 == 0 else -0.01
            await client.rotate_tool(*axis, 10.0)
        assert emu.moves == 1100 and emu.watchdog_stops == 0
        c = client.counters
        assert (c.stale_stops, c.silent_stops, c.lost) == (0, 0, 0)
    finally:
        await teardown(emu, client)


async def _write_exchange_bytes(robot, cell, new) -> int:  # type: ignore[no-untyped-def]
    world, emu, client, pm, _ = await rig(robot, cell)
    assert pm is not None
    try:
        pm.cut_after(10**9)
        await client.write_correction(np.array(new))
        return pm.forwarded
    finally:
        await teardown(emu, client, pm)


async def test_a_correction_write_cut_at_any_byte_is_decided_and_rolls_back(robot, cell) -> None:  # type: ignore[no-untyped-def]
    """Cut the link at every byte of write_correction's exchange (read, write, read
    back): afterwards the client has said exactly what the controller holds (returned:
    the new version; CorrectionNotAppliedError: the old one), a retry then lands it,
    and rollback to version 0 restores the factory values."""
    first = (0.1, 0.2, -0.3, 0.0, 0.05, -0.1)
    new = (0.7, -0.3, 0.2, 0.1, -0.4, 0.9)
    total = await _write_exchange_bytes(robot, cell, new)
    assert total > 300
    outcomes: Counter[str] = Counter()

    async def one(n: int) -> None:
        world, emu, client, pm, _ = await rig(robot, cell)
        assert pm is not None
        try:
            await client.write_correction(np.array(first))
            pm.cut_after(n)
            try:
                w = await client.write_correction(np.array(new))
                outcomes["applied"] += 1
                assert (emu.version, held(emu)) == (2, new) == (
                    w.written.version, w.written.values_deg)
            except CorrectionNotAppliedError as exc:
                outcomes["not applied"] += 1
                assert (emu.version, held(emu)) == (1, first) and exc.version == 1
                assert "WRITE_CORRECTION not applied" in str(exc), exc
                w = await client.write_correction(np.array(new))  # the retry
                assert w.written.version == 2 and held(emu) == new
            pm.faults.cut_after_bytes = None
            assert emu.version == 2  # never applied twice
            back = await client.rollback_correction(to_version=0)
            assert back.values_deg == (0.0,) * 6 and tuple(emu.correction) == (0.0,) * 6
        finally:
            await teardown(emu, client, pm)

    await each_concurrently(range(total + 1), one)
    print(f"\ncorrection write cut at each of {total + 1} byte positions:", dict(outcomes))
    assert outcomes["applied"] > 0 and outcomes["not applied"] > 0
    assert sum(outcomes.values()) == total + 1


async def test_writing_the_current_values_is_a_no_op(robot, cell) -> None:  # type: ignore[no-untyped-def]
    world, emu, client, _, _ = await rig(robot, cell, proxy_motion=False)
    try:
        v = np.array([0.5, -0.25, 1.0, -2.0, 0.125, 3.0])
        w1 = await client.write_correction(v)
        w2 = await client.write_correction(v)
        assert w1.written.version == 1 and w2.written == w2.previous == w1.written
        assert emu.version == 1
    finally:
        await teardown(emu, client)


async def test_persist_is_verified_by_persisted_version(robot, cell) -> None:  # type: ignore[no-untyped-def]
    """A controller that answers PERSIST_CORRECTION OK without saving (a failed libSave
    reported as success) is caught: persisted_version must equal the version."""
    from uscald.errors import CorrectionVerifyError
    from uscald.protocols.simple_message import Result

    class SilentlyFailingSave(ControllerEmulator):
        def _persist(self, f):  # type: ignore[no-untyped-def]
            return Result.OK, self._correction_fields()

    world = CellWorld.build(robot, cell, seed=1)
    emu = SilentlyFailingSave(world)
    mport, sport = await emu.start()
    client = StaubliController(robot, ControllerSettings(motion_port=mport, state_port=sport))
    await client.connect()
    try:
        await client.write_correction(np.array([0.1] * 6))
        with pytest.raises(CorrectionVerifyError, match="persisted_version 0 after persisting "
                                                        "version 1"):
            await client.persist_correction()
    finally:
        await teardown(emu, client)


async def _tampered_rig(robot, cell, seed: int):  # type: ignore[no-untyped-def]
    world = CellWorld.build(robot, cell, seed=seed)
    emu = ControllerEmulator(world)
    mport, sport = await emu.start()
    tp = CorrectionTamperingProxy("127.0.0.1", mport)
    client = StaubliController(robot, ControllerSettings(motion_port=await tp.start(),
                                                         state_port=sport))
    await client.connect()
    return emu, client, tp


@pytest.mark.parametrize("seed", range(6))
async def test_a_controller_that_stores_other_values_fails_the_read_back(robot, cell, seed) -> None:  # type: ignore[no-untyped-def]
    """The controller stores values other than those written (one joint off by 1e-9 to
    1e-3 deg, checksum consistent, so the controller accepts them): the write raises
    CorrectionVerifyError naming both, and what the controller holds is reported."""
    rng = np.random.default_rng(seed)
    emu, client, tp = await _tampered_rig(robot, cell, seed)
    try:
        shift = np.zeros(6)
        shift[seed % 6] = float(10.0 ** -rng.integers(3, 10))
        tp.other_values = tuple(shift)
        new = rng.uniform(-0.5, 0.5, 6)
        with pytest.raises(CorrectionVerifyError, match="read back as version 1") as err:
            await client.write_correction(new)
        assert tp.tampered == 1 and emu.version == 1
        assert repr(float(emu.correction[seed % 6])) in str(err.value)  # what it holds, named
    finally:
        await teardown(emu, client, tp)


@pytest.mark.parametrize("seed", range(3))
async def test_a_version_made_by_another_writer_fails_the_read_back(robot, cell, seed) -> None:  # type: ignore[no-untyped-def]
    """Another WRITE_CORRECTION of the same values lands between the write and its
    read-back: the values match but the version is one more than written, refused."""
    rng = np.random.default_rng(100 + seed)
    emu, client, tp = await _tampered_rig(robot, cell, seed)
    try:
        await client.write_correction(rng.uniform(-0.5, 0.5, 6))  # version 1, untouched
        tp.extra_version = True
        tp.every = True
        new = rng.uniform(-0.5, 0.5, 6)
        with pytest.raises(CorrectionVerifyError,
                           match=r"read back as version 3 .* wrote version 2"):
            await client.write_correction(new)
        assert emu.version == 3 and np.allclose(held(emu), new, atol=1e-12)
    finally:
        await teardown(emu, client, tp)


async def _exchange_bytes(robot, cell, written, request) -> int:  # type: ignore[no-untyped-def]
    """The bytes of `request`'s whole exchange (its read, the request, any read back),
    after the corrections `written` were written."""
    world, emu, client, pm, _ = await rig(robot, cell)
    assert pm is not None
    try:
        for values in written:
            await client.write_correction(np.array(values))
        pm.cut_after(10**9)
        await request(client)
        return pm.forwarded
    finally:
        await teardown(emu, client, pm)


async def test_a_persist_cut_at_any_byte_is_decided_by_reading_back(robot, cell) -> None:  # type: ignore[no-untyped-def]
    """Cut the link at every byte of persist_correction's exchange: afterwards the client
    has said what the controller saved (returned: version 1 persisted;
    CorrectionNotAppliedError: nothing saved, persisted_version still 0), and a retry
    saves it."""
    first = (0.1, 0.2, -0.3, 0.0, 0.05, -0.1)
    total = await _exchange_bytes(robot, cell, [first], lambda c: c.persist_correction())
    outcomes: Counter[str] = Counter()

    async def one(n: int) -> None:
        world, emu, client, pm, _ = await rig(robot, cell)
        assert pm is not None
        try:
            await client.write_correction(np.array(first))
            pm.cut_after(n)
            try:
                saved = await client.persist_correction()
                outcomes["saved"] += 1
                assert (saved.version, saved.persisted_version, emu.persisted_version) == (
                    1, 1, 1)
            except CorrectionNotAppliedError as exc:
                outcomes["not saved"] += 1
                assert emu.persisted_version == 0 and exc.version == 1
                assert "PERSIST_CORRECTION of version 1 not applied" in str(exc), exc
                pm.faults.cut_after_bytes = None
                assert (await client.persist_correction()).persisted_version == 1
            assert emu.version == 1  # a persist makes no version
        finally:
            await teardown(emu, client, pm)

    await each_concurrently(range(total + 1), one)
    print(f"\npersist cut at each of {total + 1} byte positions:", dict(outcomes))
    assert outcomes["saved"] > 0 and outcomes["not saved"] > 0


async def test_a_rollback_cut_at_any_byte_is_decided_by_reading_back(robot, cell) -> None:  # type: ignore[no-untyped-def]
    """Cut the link at every byte of rollback_correction's exchange (version 2 back to
    version 1's values): returned, the controller holds version 3 with them;
    CorrectionNotAppliedError: it still holds version 2, and a retry lands it once."""
    first, second = (0.1, 0.2, -0.3, 0.0, 0.05, -0.1), (0.7, -0.3, 0.2, 0.1, -0.4, 0.9)

    total = await _exchange_bytes(robot, cell, [first, second],
                                  lambda c: c.rollback_correction(to_version=1))
    outcomes: Counter[str] = Counter()

    async def one(n: int) -> None:
        world, emu, client, pm, _ = await rig(robot, cell)
        assert pm is not None
        try:
            await client.write_correction(np.array(first))
            await client.write_correction(np.array(second))
            pm.cut_after(n)
            try:
                back = await client.rollback_correction(to_version=1)
                outcomes["applied"] += 1
                assert (back.version, back.values_deg) == (3, first) == (emu.version, held(emu))
            except CorrectionNotAppliedError as exc:
                outcomes["not applied"] += 1
                assert (emu.version, held(emu)) == (2, second) and exc.version == 2
                assert "ROLLBACK_CORRECTION to version 1 not applied" in str(exc), exc
                pm.faults.cut_after_bytes = None
                back = await client.rollback_correction(to_version=1)  # the retry
                assert (back.version, held(emu)) == (3, first)
            assert emu.version == 3  # never applied twice
        finally:
            await teardown(emu, client, pm)

    await each_concurrently(range(total + 1), one)
    print(f"\nrollback cut at each of {total + 1} byte positions:", dict(outcomes))
    assert outcomes["applied"] > 0 and outcomes["not applied"] > 0


@pytest.mark.parametrize("name", ["WRITE_CORRECTION", "ROLLBACK_CORRECTION",
                                  "PERSIST_CORRECTION"])
async def test_a_correction_request_whose_read_back_fails_says_its_outcome_is_unknown(
        robot, cell, name) -> None:  # type: ignore[no-untyped-def]
    """The link cut inside the request and the controller not reachable again: neither
    applied nor not applied can be said, and the error says so, naming the request and
    the fault (never a CorrectionNotAppliedError: that would be a guess)."""
    world, emu, client, pm, _ = await rig(robot, cell)
    assert pm is not None
    request = {"WRITE_CORRECTION": lambda: client.write_correction(np.array([0.3] * 6)),
               "ROLLBACK_CORRECTION": lambda: client.rollback_correction(),
               "PERSIST_CORRECTION": lambda: client.persist_correction()}[name]
    try:
        await client.write_correction(np.array([0.1] * 6))  # version 1
        pm.cut_after(10**9)
        await client.read_correction()  # each request starts with one
        pm.cut_after(pm.forwarded + 8)  # 8 bytes into the request's frame
        pm.refuse = True
        with pytest.raises(RobotConnectionError,
                           match=rf"{name}: controller \S+: link lost: .*; outcome unknown, "
                                 r"read-back failed: ") as err:
            await request()
        assert not isinstance(err.value, CorrectionNotAppliedError)
    finally:
        await teardown(emu, client, pm)


async def _emulated(robot, cell, emulator: type[ControllerEmulator]):  # type: ignore[no-untyped-def]
    world = CellWorld.build(robot, cell, seed=1)
    emu = emulator(world)
    mport, sport = await emu.start()
    s = ControllerSettings(motion_port=mport, state_port=sport)
    client = StaubliController(robot, s)
    await client.connect()
    return emu, client, s


class _RollsBackToZeros(ControllerEmulator):
    """A rollback that restores the factory's zeros whatever version it is asked for (an
    application that indexes its history wrong)."""

    def _rollback(self, f):  # type: ignore[no-untyped-def]
        result, fields = super()._rollback(f)
        if result == Result.OK:
            self.correction = np.zeros(6)
            self.history[self.version] = self.correction.copy()
            fields = self._correction_fields()
        return result, fields


class _RollsBackTwice(ControllerEmulator):
    """A rollback applied twice: the controller makes two versions of it."""

    def _rollback(self, f):  # type: ignore[no-untyped-def]
        result, fields = super()._rollback(f)
        if result == Result.OK:
            self._new_version(self.correction)
            fields = self._correction_fields()
        return result, fields


A = (0.5, -0.25, 0.125, 1.0, -2.0, 0.75)
B = (0.25, 0.5, -1.0, 0.0, 1.5, -0.5)


@pytest.mark.parametrize("to_version", [1, None], ids=["to-version-1", "the-one-before"])
async def test_a_rollback_that_restores_other_values_is_refused(robot, cell, to_version) -> None:  # type: ignore[no-untyped-def]
    """Asked for version 1's values (by number, or as the one before the current), the
    controller restores others: refused, naming what it holds and what was expected."""
    emu, client, _ = await _emulated(robot, cell, _RollsBackToZeros)
    try:
        w = await client.write_correction(np.array(A))
        await client.write_correction(np.array(B))
        with pytest.raises(CorrectionVerifyError) as err:
            await client.rollback_correction(to_version)
        msg = str(err.value)
        assert "rollback to version 1 read back as version 3 " in msg, msg
        assert f"expected version 3 {list(w.written.values_deg)}" in msg, msg
    finally:
        await teardown(emu, client)


async def test_a_rollback_that_makes_another_version_is_refused(robot, cell) -> None:  # type: ignore[no-untyped-def]
    """The values right, the version not the next one (two made): refused, by this client
    and by one that has not seen the target version's values (another daemon wrote it:
    the values cannot be checked, the version still is)."""
    emu, client, settings = await _emulated(robot, cell, _RollsBackTwice)
    try:
        await client.write_correction(np.array(A))
        await client.write_correction(np.array(B))
        with pytest.raises(CorrectionVerifyError, match=r"read back as version 4 .*, expected "
                                                        r"version 3 \["):
            await client.rollback_correction(to_version=1)
        await client.close()
        other = StaubliController(robot, settings)
        await other.connect()
        try:
            with pytest.raises(CorrectionVerifyError, match=r"rollback to version 1 read back "
                               r"as version 6 .*, expected version 5 \(values unknown\)"):
                await other.rollback_correction(to_version=1)
        finally:
            await other.close()
    finally:
        await teardown(emu, client)


@pytest.mark.parametrize("seed", range(2))
async def test_a_write_whose_reply_is_lost_is_decided_by_reading_back(robot, cell, seed) -> None:  # type: ignore[no-untyped-def]
    """The controller applies the write and its reply never reaches the client (the link
    cut): read back, the write is returned as applied; if another writer's write landed
    in between (one version more than written), refused."""
    rng = np.random.default_rng(200 + seed)
    emu, client, tp = await _tampered_rig(robot, cell, seed)
    try:
        tp.lose_reply = True
        new = rng.uniform(-0.5, 0.5, 6)
        w = await client.write_correction(new)
        assert tp.tampered == 1 and w.written.version == emu.version == 1
        assert np.allclose(w.written.values_deg, new, atol=1e-12)
        tp.tampered = 0
        tp.extra_version = True
        new = rng.uniform(-0.5, 0.5, 6)
        with pytest.raises(CorrectionVerifyError,
                           match=r"read back as version 3 .* wrote version 2"):
            await client.write_correction(new)
        assert tp.tampered == 1 and emu.version == 3
    finally:
        await teardown(emu, client, tp)
