"""Bounded retries at the device layer (uscald.devices.retry): a GateConfigAck a whole
second late at one pose of a run (the path to the host held back, as on a busy PC) does
not fail the run: the gate configuration is sent again, its retry counted, and the run
succeeds with every observation."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import pytest
from fakes.faulty_can import FaultyCanRelay

from uscald.calibration import (
    CellDevices,
    DeviceEndpoints,
    MeasuredObservation,
    RunOptions,
    close_devices,
    open_devices,
    run_calibration,
)
from uscald.config import CellConfig
from uscald.devices import retry as retry_module
from uscald.devices.digitizer import DigitizerLinkError
from uscald.devices.pulser import PulserLinkError
from uscald.devices.retry import LinkLatency, RetryCounters, RetryPolicy, link_lost, retried
from uscald.errors import CorrectionNotAppliedError, RobotConnectionError
from uscald.kinematics import RobotModel
from uscald.sim.cell import EmulatedCell


@asynccontextmanager
async def relayed(robot: RobotModel, cell: CellConfig, seed: int
                  ) -> AsyncIterator[tuple[EmulatedCell, FaultyCanRelay, CellDevices]]:
    """The emulated cell with the fault relay between its digitizer and the client."""
    dev, host = f"late-dev-{seed}", f"late-host-{seed}"
    emu = EmulatedCell(robot, cell, seed, can_channel=dev)
    ends = await emu.start()
    relay = FaultyCanRelay(dev, host, seed=seed)
    d = ends.as_dict()
    d["digitizer"]["channel"] = host
    devices = await open_devices(robot, DeviceEndpoints.of(d))
    try:
        yield emu, relay, devices
    finally:
        await close_devices(devices)
        relay.close()
        await emu.close()


@pytest.mark.parametrize("seed", range(3))
async def test_a_gate_ack_1_s_late_at_one_pose_does_not_fail_the_run(
        robot: RobotModel, cell: CellConfig, seed: int) -> None:
    async with relayed(robot, cell, seed) as (emu, relay, devices):
        taken: list[MeasuredObservation] = []

        def sink(m: MeasuredObservation) -> None:
            taken.append(m)
            if m.index == 4 + seed:  # inside the coarse round: the next gate's ack late
                relay.hold_next_ack_s = 1.0

        run = await run_calibration(robot, cell, devices,
                                    RunOptions.for_cell(cell, seed=seed, fine_poses=6,
                                                        dry_run=True), sink=sink)
        assert relay.acks_held == 1  # the fault happened
        assert devices.digitizer.retries.retries["gate configuration"] >= 1
        assert devices.digitizer.retries.gave_up["gate configuration"] == 0
        assert run.result.n_observations == len(taken) and run.missed == 0
        # in the run's record (its notes: the report shows them)
        assert any("requests sent again after a late answer" in n
                   and "digitizer gate configuration" in n for n in run.notes), run.notes
        assert not emu.world.arm.moving


async def test_retries_are_bounded_and_the_last_failure_says_so() -> None:
    calls: list[float] = []

    async def late(timeout_s: float) -> int:
        calls.append(timeout_s)
        raise TimeoutError(f"no answer within {timeout_s:.3g} s")

    counters = RetryCounters()
    with pytest.raises(TimeoutError, match=r"gave up after 3 attempts"):
        await retried("q", late, where="dev", floor_s=0.01, latency=LinkLatency(),
                      policy=RetryPolicy(attempts=3, budget_s=5.0), counters=counters,
                      transient=(TimeoutError,))
    assert calls == [0.01, 0.02, 0.04]  # from the floor, growing
    assert (counters.attempts["q"], counters.retries["q"], counters.gave_up["q"]) == (3, 2, 1)


async def test_the_budget_cuts_the_last_wait_and_ends_the_retries_on_its_clock(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """On a clock the calls advance by their whole wait (answers never come; binary
    fractions, so the budget's edge is exact): a retry is sent while a floor's wait is
    left (at the edge too), its wait cut to what is left; the figures of the last
    failure, the counters across two requests and the latency of an answer are the
    clock's (mutation testing, issue 21: only the attempts' bound had a test)."""
    class Clock:
        t = 100.0

        def monotonic(self) -> float:
            return self.t

    clock = Clock()
    monkeypatch.setattr(retry_module, "time", clock)
    calls: list[float] = []

    async def late(timeout_s: float) -> int:
        calls.append(timeout_s)
        clock.t += timeout_s
        raise TimeoutError("no answer")

    counters, policy = RetryCounters(), RetryPolicy(attempts=10, budget_s=1.0)
    for n in (1, 2):
        calls.clear()
        with pytest.raises(TimeoutError, match=r"gave up after 3 attempts in 1\.00 s"):
            await retried("q", late, where="dev", floor_s=0.25, latency=LinkLatency(),
                          policy=policy, counters=counters, transient=(TimeoutError,))
        # 0.25, then 0.5 (to 0.75 s: a floor's wait left), then the 0.25 s left, not 1 s
        assert calls == [0.25, 0.5, 0.25]
        assert (counters.attempts["q"], counters.gave_up["q"]) == (3 * n, n)

    async def answers(timeout_s: float) -> int:
        clock.t += 0.125
        return 7

    latency = LinkLatency()
    assert await retried("q", answers, where="dev", floor_s=0.25, latency=latency,
                         policy=policy, counters=counters, transient=(TimeoutError,)) == 7
    assert latency.p90_s == 0.125


@pytest.mark.parametrize("bad", [{"attempts": 0}, {"budget_s": 0.0}, {"growth": 0.99},
                                 {"ceiling_s": 0.0}])
def test_a_retry_policy_out_of_its_bounds_is_refused_at_its_bounds_accepted(bad) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match=r"attempts >= 1, budget_s > 0, growth >= 1 and "
                                         r"ceiling_s > 0"):
        RetryPolicy(**bad)
    # each bound itself, and values between 0 and 1 or 2 where a bound is 0 or 1
    RetryPolicy(attempts=1, budget_s=0.5, growth=1.0, ceiling_s=0.5)
    RetryPolicy(growth=1.5)


def test_a_link_lost_names_its_device_a_correction_never() -> None:
    """What a run waits out (uscald.calibration) is a device's link lost; a correction
    request whose link failed is decided by reading back, never waited out."""
    assert link_lost(RobotConnectionError("controller: link lost")) == "controller"
    assert link_lost(CorrectionNotAppliedError("not applied", 3)) is None
    assert link_lost(PulserLinkError("pulser: link lost")) == "pulser"
    assert link_lost(DigitizerLinkError("digitizer: cannot send")) == "digitizer"
    assert link_lost(TimeoutError("late")) is None


def test_the_wait_follows_the_measured_latency_above_its_floor() -> None:
    lat, policy = LinkLatency(), RetryPolicy(latency_factor=10.0, ceiling_s=3.0)
    assert lat.timeout_s(0.5, policy) == 0.5  # nothing measured: the floor
    for _ in range(20):
        lat.record(0.001)
    assert lat.timeout_s(0.5, policy) == 0.5  # a quiet link: the floor
    for _ in range(20):
        lat.record(0.12)  # a busy machine: answers in 120 ms
    assert lat.timeout_s(0.5, policy) == pytest.approx(1.2)
    lat.record(5.0)
    assert lat.timeout_s(0.5, policy) <= 3.0  # never past the ceiling


@pytest.mark.parametrize("seed", range(3))
async def test_a_burst_gone_quiet_at_one_pose_is_measured_again_not_a_run_lost(
        robot: RobotModel, cell: CellConfig, seed: int) -> None:
    async with relayed(robot, cell, seed) as (emu, relay, devices):
        def sink(m: MeasuredObservation) -> None:
            if m.index == 4 + seed:  # inside the coarse round: the next burst all lost,
                relay.lose_next_burst = 3  # each of its 3 attempts (the client's retries)

        # 10 fine poses: the cell's checks with a margin (6 passed them by a hair, as
        # service_daemon.SHORT_RUN says)
        run = await run_calibration(robot, cell, devices,
                                    RunOptions.for_cell(cell, seed=seed, fine_poses=10,
                                                        dry_run=True), sink=sink)
        assert relay.bursts_lost == 3
        again = [n for n in run.notes if "measured again after a transient fault" in n]
        assert len(again) == 1 and "bus quiet" in again[0], run.notes
        assert run.missed == 0  # the pose measured, not skipped
        assert not emu.world.arm.moving
