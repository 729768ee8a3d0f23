"""Time on the wire (drivers/staubli_val3/PROTOCOL.md and drivers/pulser/DIGITIZER.md,
Time): the controller's samples on its clock, the digitizer's firing times brought onto
it by the sync pulse, the joints interpolated at a firing time within the error budget
of PROTOCOL.md; and the pieces alone (wraps, gaps, pairing)."""

from __future__ import annotations

import asyncio
import itertools

import can
import numpy as np
import pytest
from conftest import eventually

from uscald.devices.controller import ControllerSettings, StaubliController
from uscald.devices.digitizer import Digitizer, DigitizerSettings
from uscald.protocols.simple_message import TICK_WRAP
from uscald.sim.controller import ControllerEmulator, StreamTiming
from uscald.sim.digitizer import DeviceClock, DigitizerEmulator
from uscald.sim.world import CellWorld
from uscald.timebase import DEVICE_WRAP, ClockSync, JointSamples, TimebaseError

_ids = itertools.count()


# ------------------------------------------------------------------ samples
def test_ticks_unwrap_across_the_wrap_and_times_stay_monotone() -> None:
    s = JointSamples()
    ticks = [TICK_WRAP - 3, TICK_WRAP - 2, TICK_WRAP - 1, 0, 1, 2]
    for i, k in enumerate(ticks):
        assert s.add(k, np.full(6, float(i)), 4000)
    t = s.times_s()
    assert np.all(np.diff(t) == pytest.approx(0.004)) and s.gaps == 0
    assert not s.add(1, np.zeros(6), 4000) and s.repeats == 1  # a repeat: dropped
    # the joints halfway between the samples at the wrap
    assert s.at(float(t[2] + t[3]) / 2) == pytest.approx(np.full(6, 2.5))


def test_interpolation_has_no_answer_outside_the_samples_or_across_a_gap() -> None:
    s = JointSamples()
    for k in (10, 11, 13, 14):  # tick 12 missing (a receiver overrun)
        s.add(k, np.full(6, float(k)), 4000)
    assert s.gaps == 1
    assert s.at(10.5 * 0.004) == pytest.approx(np.full(6, 10.5))
    assert s.at(13.25 * 0.004) == pytest.approx(np.full(6, 13.25))
    for t in (12.5 * 0.004, 9.9 * 0.004, 14.1 * 0.004):
        with pytest.raises(TimebaseError):
            s.at(t)


# -------------------------------------------------------------- clock sync
def _edges(sync: ClockSync, n: int, *, drift_ppm: float = 40.0, dev_offset_s: float = 4294.0,
           ctl_offset_s: float = 500.0, jitter_s: float = 0.0, count_offset: int = 7,
           seed: int = 0, start: int = 0) -> None:
    """`n` edges, 1 s apart in true time, seen by both sides (the digitizer's clock
    near its wrap, running `drift_ppm` fast), the controller's report arriving 15 ms
    after the digitizer's."""
    rng = np.random.default_rng(seed)
    for k in range(start, start + n):
        t = float(k)
        sync.controller_edge(k % 65536, t + ctl_offset_s - sync.delay_s, arrival_s=t + 0.015)
        e = t + float(rng.uniform(-jitter_s, jitter_s))
        dev = int((e + dev_offset_s) * (1 + drift_ppm * 1e-6) * 1e6) % DEVICE_WRAP
        sync.digitizer_edge((k - count_offset) % 65536, dev, arrival_s=t)


def test_the_relation_takes_offset_and_drift_across_the_device_wrap() -> None:
    sync = ClockSync(period_s=1.0)
    with pytest.raises(TimebaseError, match="0 sync edge"):
        sync.to_controller_s(0)
    _edges(sync, 6)  # the device's clock wraps after 0.97 s
    assert sync.ready and sync.resets == 0
    for t in (2.25, 5.5, 7.9):  # inside, and extrapolated up to 3 periods
        dev = int((t + 4294.0) * (1 + 40e-6) * 1e6) % DEVICE_WRAP
        assert sync.to_controller_s(dev) == pytest.approx(t + 500.0, abs=2e-6)
    with pytest.raises(TimebaseError, match="sync pulse stopped"):
        sync.to_controller_s(int((9.5 + 4294.0) * (1 + 40e-6) * 1e6) % DEVICE_WRAP)


def test_an_edge_lost_on_one_side_starts_the_relation_again() -> None:
    sync = ClockSync(period_s=1.0)
    _edges(sync, 4)
    assert len(sync.pairs) == 4
    # the digitizer restarted: its counter starts again, the offset changes
    _edges(sync, 3, start=4, count_offset=-100)
    assert sync.resets == 1 and len(sync.pairs) == 3
    # an edge a second off the relation (paired by its counter, from another edge)
    sync.controller_edge(7, 7 + 500.0 - sync.delay_s, arrival_s=7.015)
    sync.digitizer_edge((7 + 100) % 65536,
                        int((8.0 + 4294.0) * (1 + 40e-6) * 1e6) % DEVICE_WRAP, arrival_s=7.0)
    assert sync.resets == 2 and len(sync.pairs) == 1 and not sync.ready


# --------------------------------------------------- end to end, emulated cell
async def test_joints_at_the_digitizers_firing_times_within_the_budget(robot, cell) -> None:  # type: ignore[no-untyped-def]
    """The emulated cell in real time: the controller's samples are monotone, one cycle
    apart; the digitizer's firing times, brought onto the controller's clock by the sync
    edges, fall within the timing budget of PROTOCOL.md (Time) of the true ones, and the
    joints interpolated there within the budget of the joints the arm was commanded to
    at the firing (a path of J1 at 10 %, pulses fired while it moves)."""
    world = CellWorld.build(robot, cell, seed=4, noise="none", time_scale=1.0)
    stream = StreamTiming(sync_period_s=0.1)
    emu = ControllerEmulator(world, stream=stream)
    mport, sport = await emu.start()
    ch = f"timebase-{next(_ids)}"
    dev_emu = DigitizerEmulator(world, can.Bus(interface="virtual", channel=ch),
                                clock=DeviceClock(offset_s=4294.5, drift_ppm=45.0))
    await dev_emu.start()
    ctl = StaubliController(robot, ControllerSettings(motion_port=mport, state_port=sport,
                                                      speed_cap_pct=50.0))
    dig = Digitizer(DigitizerSettings(channel=ch))
    sync = ClockSync(period_s=stream.sync_period_s, delay_s=stream.sync_delay_s)
    ctl.sync_listener, dig.sync_listener = sync.controller_edge, sync.digitizer_edge
    try:
        await ctl.connect()
        await dig.start()
        await dig.configure_gate(dev_emu.config)
        await eventually(lambda: len(sync.pairs) >= 3, "three sync edges paired")
        here = ctl.joints_deg
        assert here is not None
        steps = np.array([[8.0, 0, 0, 0, 0, 0], [16.0, 0, 0, 0, 0, 0], [24.0, 0, 0, 0, 0, 0]])
        move = asyncio.create_task(ctl.move_path(here + steps, 10.0))
        await eventually(lambda: ctl.path_progress[1] >= 0, "the path past its first point")
        traj = emu.trajectory
        assert traj is not None
        burst = await dig.acquire(20, stamped=True)
        await move
        fired = dict(dev_emu.fired)
        assert len(burst.fire_us) == len(burst.results) == 20
        stamps = [(fired[r.pulse_counter], u) for r, u in zip(burst.results, burst.fire_us,
                                                               strict=True) if u is not None]
        assert len(stamps) == 20
        latest = max(sync.to_controller_s(u) for _, u in stamps)
        await eventually(lambda: ctl.samples.last_s >= latest, "the samples past the burst")
        # the samples: monotone, one cycle apart, no gap, no repeat
        t = ctl.samples.times_s()
        assert np.allclose(np.diff(t), stream.cycle_s, rtol=0, atol=1e-9)
        assert ctl.samples.gaps == 0 and ctl.samples.repeats == 0
        # the budget (PROTOCOL.md, Time): the output's jitter, the line, 1 us
        timing_s = stream.sync_jitter_s + 5e-5 + 1e-6
        v1 = 0.1 * robot.speed_max_deg_s[0]  # deg/s: J1 at 10 %, the path's speed
        a1 = v1 / world.physics.timing.ramp_s
        budget_deg = v1 * timing_s + a1 * stream.cycle_s**2 / 8 + 1e-9
        for t_world, u in stamps:
            t_ctl = sync.to_controller_s(u)
            assert abs(t_ctl - emu.controller_time_s(t_world)) <= timing_s
            q = ctl.samples.at(t_ctl)
            assert np.max(np.abs(q - traj.at(t_world))) <= budget_deg
        # the pulses were fired while the arm moved: the test says something
        assert np.ptp([traj.at(t)[0] for t, _ in stamps]) > 0.05
    finally:
        await ctl.close()
        await dig.close()
        await dev_emu.close()
        dev_emu.bus.shutdown()
        await emu.close()
