"""The calibration run through the devices, against the emulated cell.

The run is given the cell's nominal configuration and three device clients; the
emulators hold the truth. Each failure the procedure promises to survive is made to
happen, over several seeds, and the test checks what its name says: the run fails at
that phase with a message for the operator, the arm is left stopped and settled, and
the controller's correction is untouched.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import os
import re
import subprocess
import sys
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import Any

import numpy as np
import pytest
from fakes.correction_faults import CorrectionTamperingProxy
from fakes.held_clock import HeldClock

from uscald.calibration import (
    CalibrationFailedError,
    CellDevices,
    DeviceEndpoints,
    MeasuredObservation,
    Phase,
    ProgressEvent,
    RunOptions,
    _persist,
    _restore,
    _restore_unverified,
    _Run,
    close_devices,
    open_devices,
    run_calibration,
)
from uscald.config import CellConfig, load_cell
from uscald.devices.controller import Correction, CorrectionWrite
from uscald.errors import RobotConnectionError
from uscald.geometry import CalibrationBlock
from uscald.identification.observations import CalibrationResult
from uscald.kinematics import RobotModel
from uscald.offload import in_thread
from uscald.service.children import Worker
from uscald.sim.cell import EmulatedCell
from uscald.verification import block_seen_with_tool, estimated_block, top_face, verify


@asynccontextmanager
async def emulated(robot: RobotModel, cell: CellConfig, seed: int,
                   tamper: CorrectionTamperingProxy | None = None,
                   **kw: Any) -> AsyncIterator[tuple[EmulatedCell, CellDevices]]:
    """The emulated cell and the run's device clients; `tamper` (not started) goes
    between the controller client and the emulated controller's motion port."""
    emu = EmulatedCell(robot, cell, seed, can_channel=f"cal-{seed}-{id(cell)}", **kw)
    ends = await emu.start()
    where = ends.as_dict()
    if tamper is not None:
        tamper.target = (ends.host, ends.motion_port)
        where["controller"]["motion_port"] = await tamper.start()
    devices = await open_devices(robot, DeviceEndpoints.of(where))
    try:
        yield emu, devices
    finally:
        await close_devices(devices)
        if tamper is not None:
            await tamper.close()
        await emu.close()


def assert_left_safe(emu: EmulatedCell) -> None:
    """The arm settled and the controller's correction never written."""
    assert not emu.world.arm.moving
    assert emu.controller.version == 0
    assert np.all(emu.controller.correction == 0.0)


def test_the_run_sees_nothing_of_the_emulated_cell() -> None:
    # The procedure's modules import nothing of uscald.sim (ophyd-async's contract).
    code = ("import sys, uscald.calibration, uscald.search, uscald.tof, "
            "uscald.identification.sequential; "
            "print(sorted(m for m in sys.modules if m.startswith('uscald.sim')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "[]"


async def test_a_whole_run_through_the_wire_finds_the_hidden_zero(robot, cell) -> None:  # type: ignore[no-untyped-def]
    taken: list[MeasuredObservation] = []
    events: list[ProgressEvent] = []
    async with emulated(robot, cell, 11) as (emu, devices):
        # The run gets the three clients and the nominal config: nothing else. The
        # emulated arm has its own D-H table (factory errors), the block is levelled
        # within 0.05 deg: the cell config's extended identification, by default.
        assert emu.world.truth.robot is not None
        run = await run_calibration(robot, cell, devices, RunOptions.for_cell(cell, seed=11),
                                    sink=taken.append, progress=events.append)
        assert run.result.identifiable  # the extended fit's identifiable set
        err = run.result.offsets_deg - emu.world.truth.true_offsets_deg(robot)
        assert np.max(np.abs(err)) < 0.005
        assert np.all(np.abs(err) < 3 * run.result.offset_sigma_deg)
        # Sunk one by one as taken, in order; every observation of the result among them.
        assert [m.index for m in taken] == list(range(len(run.peaks)))
        assert len(taken) == run.result.n_observations
        assert {m.phase for m in taken} >= {Phase.PREFLIGHT, Phase.TEACH, Phase.COARSE,
                                           Phase.FINE}
        f = [e.fraction for e in events]
        assert f == sorted(f) and f[-1] == 1.0
        # Written, read back, verified on the block with the correction applied.
        assert emu.controller.version == 1
        # the controller holds the deployable offsets (its own nominal kinematics' best
        # over the scan volume), in its own convention (a sign per joint); the identified
        # ones stay in the result beside them
        ctl = emu.controller
        assert run.deployment is not None and run.correction_offsets_deg is not None
        assert np.allclose(ctl.conv.delta_to_model(ctl.correction), run.deployment.offsets_deg)
        assert np.array_equal(run.correction_offsets_deg, run.deployment.offsets_deg)
        # (joint 6's for the beam: docs/method.md, section 13)
        assert np.array_equal(run.deployment.identified_offsets_deg,
                              run.result.for_beam().offsets_deg)
        assert (run.deployment.residual.rms_mm
                < run.deployment.identified_residual.rms_mm)
        assert run.verification is not None and run.verification.measured
        assert run.verification.max_abs_height_error_mm < 0.05
        # ... and as the cell's own programs reach the points (test below)
        nominal = run.verification.nominal_height_error_mm
        assert nominal is not None and nominal.shape == run.verification.height_error_mm.shape
        assert not emu.world.arm.moving
        # The moves the budget counts are the moves the controller made.
        assert run.budget.moves == emu.controller.moves


async def test_the_verification_is_measured_as_the_cells_kinematics_reach_it(robot, cell) -> None:  # type: ignore[no-untyped-def]
    """After a real apply the 20 points are measured twice through the devices: with the
    calibrated model's joints (compensated), and as the cell's own programs reach them,
    the controller's nominal kinematics with the correction it holds. A worn arm with its
    identified offsets written (`correction = "identified"`: the D-H deltas' share stays
    in the cell's own moves, larger than the deployable offsets leave it): the two differ
    as the truth says. Both heights are against the block as the run estimated it, whose
    error is common to both; the arm's repeatability (~0.0007 deg a joint at each settle)
    and the echo's timing make ~12 um of noise a point."""
    ident = cell.model_copy(update={"correction": "identified"})
    async with emulated(robot, ident, 3, model="worn") as (emu, devices):
        run = await run_calibration(robot, ident, devices,
                                    RunOptions.for_cell(ident, seed=3, fine_poses=20))
        ver = run.verification
        assert ver is not None and ver.measured and ver.nominal_height_error_mm is not None
        truth = emu.world.truth
        mount, block = cell.transducer.to_mount(), cell.block.to_block()
        figs = verify(robot, mount, block, run.result,
                      np.array(cell.verification_reference_deg), emu.world.true_point,
                      block_seen_with_tool(truth.block, truth.mount, mount),
                      deployed_offsets_deg=run.correction_offsets_deg)
    assert np.array_equal(run.correction_offsets_deg, run.result.for_beam().offsets_deg)
    est = estimated_block(block, run.result)
    up = est.rotation.T @ est.face_normals[top_face(est)]  # the top face's normal, block frame
    assert figs.deployed_block_mm is not None
    truth_gap = (figs.deployed_block_mm - figs.after_block_mm) @ up
    measured_gap = ver.nominal_height_error_mm - ver.height_error_mm
    off = measured_gap - truth_gap
    print(f"nominal - compensated heights: truth {np.round(truth_gap * 1e3, 1)} um; "
          f"measured - truth: mean {off.mean() * 1e3:.1f}, RMS "
          f"{np.sqrt(np.mean(off ** 2)) * 1e3:.1f} um")
    # the worn arm's deltas in the cell's own moves, well beyond the noise ...
    assert np.max(np.abs(truth_gap)) > 0.1
    # ... measured as the truth has them, point by point, within the noise
    assert abs(float(np.mean(off))) < 0.012
    assert float(np.sqrt(np.mean(off ** 2))) < 0.035
    assert ver.nominal_max_abs_height_error_mm == pytest.approx(
        float(np.max(np.abs(ver.nominal_height_error_mm))))


class _InTheWorker:
    """An Offload (uscald.offload) through the daemon's Worker process, counting what
    it is handed: everything must pickle, there and back."""

    def __init__(self) -> None:
        self.worker = Worker("uscald-test")
        self.calls: collections.Counter[str] = collections.Counter()

    async def __call__(self, fn: Any, *args: Any) -> Any:
        self.calls[getattr(fn, "func", fn).__qualname__] += 1
        return await self.worker.run(fn, *args)


# What a dry run hands to its offload every time (the cone's targets and the standoffs
# only where the echo is not at the prediction).
HEAVY = {"check_reach", "teach_order", "predicted", "provisional_zero", "plan_poses",
         "identify", "identify_weighted", "taylor_step_offsets", "tilt_targets",
         "verification_plan", "predicted_height_sigma_mm"}


async def test_a_dry_run_writes_nothing_and_predicts_the_verification(robot, cell) -> None:  # type: ignore[no-untyped-def]
    # (its CPU-heavy calls in a process of their own, as in the daemon)
    offload = _InTheWorker()
    try:
        async with emulated(robot, cell, 12) as (emu, devices):
            run = await run_calibration(robot, cell, devices,
                                        RunOptions.for_cell(cell, seed=12, dry_run=True),
                                        offload=offload)
            assert run.correction_written is None
            assert_left_safe(emu)
        assert await offload.worker.run(os.getpid) != os.getpid()
    finally:
        offload.worker.close()
    assert set(offload.calls) >= HEAVY, HEAVY - set(offload.calls)
    # one prediction per pose measured or skipped
    assert offload.calls["predicted"] == len(run.peaks) + run.missed
    assert run.verification is not None and not run.verification.measured
    # 2 sigma of the height from the offsets' sigmas alone (their correlations with
    # the D-H deltas left out: conservative), within the cell's limit
    assert run.verification.passed
    assert run.verification.max_abs_height_error_mm < cell.checks.max_verification_height_mm


def _failing(robot: RobotModel, cell: CellConfig, seed: int, phase: Phase, words: str,
             *, mutate: Callable[[EmulatedCell], None] | None = None,
             during: Callable[[EmulatedCell, CellDevices, MeasuredObservation], None]
             | None = None, reconnect_budget_s: float | None = None,
             digitizer_request_timeout_s: float | None = None, **kw: Any) -> None:
    opt = SHORT(seed)
    if reconnect_budget_s is not None:
        opt = dataclasses.replace(opt, reconnect_budget_s=reconnect_budget_s)

    async def go() -> None:
        async with emulated(robot, cell, seed, **kw) as (emu, devices):
            if mutate is not None:
                mutate(emu)
            if digitizer_request_timeout_s is not None:
                assert devices.digitizer is not None
                devices.digitizer.settings = dataclasses.replace(
                    devices.digitizer.settings, request_timeout_s=digitizer_request_timeout_s)

            def sink(m: MeasuredObservation) -> None:
                if during is not None:
                    during(emu, devices, m)

            with pytest.raises(CalibrationFailedError) as err:
                await run_calibration(robot, cell, devices, opt, sink=sink)
            assert err.value.phase == phase, err.value
            assert words in str(err.value), err.value
            await asyncio.sleep(0.05)
            assert_left_safe(emu)

    asyncio.run(go())


SEEDS = range(3)


def SHORT(seed: int) -> RunOptions:  # noqa: N802
    """A run with a short fine round: the failures, not the accuracy, are under test."""
    return RunOptions.for_cell(load_cell(), seed=seed, fine_poses=6)


@pytest.mark.parametrize("seed", SEEDS)
def test_water_out_of_range_fails_the_preflight(robot, cell, seed: int) -> None:  # type: ignore[no-untyped-def]
    def hot(emu: EmulatedCell) -> None:
        emu.world.truth = dataclasses.replace(emu.world.truth, water_temperature_c=45.0)

    _failing(robot, cell, seed, Phase.PREFLIGHT, "is outside the range [10, 35] degC", mutate=hot)


@pytest.mark.parametrize("seed", SEEDS)
def test_a_pose_outside_the_limits_fails_the_preflight(robot, cell, seed: int) -> None:  # type: ignore[no-untyped-def]
    teach = list(cell.teach)
    teach[1] = teach[1].model_copy(update={"joints_deg": [0.0, 150.0, 20.0, 180.0, 67.5, 90.0]})
    bad = cell.model_copy(update={"teach": teach})
    _failing(robot, bad, seed, Phase.PREFLIGHT, "J2 = 150.0000 deg is outside its range")


@pytest.mark.parametrize("seed", SEEDS)
def test_no_echo_in_the_cone_fails_at_the_first_pose(robot, cell, seed: int) -> None:  # type: ignore[no-untyped-def]
    def block_gone(emu: EmulatedCell) -> None:
        b = emu.world.truth.block
        far = CalibrationBlock(b.corner_mm + np.array([0.0, 0.0, -400.0]), b.normals,
                               b.size_mm, b.tilt_rad)
        emu.world.truth = dataclasses.replace(emu.world.truth, block=far)

    _failing(robot, cell, seed, Phase.PREFLIGHT, "no echo anywhere within", mutate=block_gone)


@pytest.mark.parametrize("seed", SEEDS)
def test_a_face_out_of_reach_fails_naming_it(robot, cell, seed: int) -> None:  # type: ignore[no-untyped-def]
    far = cell.model_copy(update={"block": cell.block.model_copy(
        update={"corner_mm": [2725.0, 140.0, -235.0]})})
    _failing(robot, far, seed, Phase.PREFLIGHT, "face -x is out of reach")


@pytest.mark.parametrize("seed", SEEDS)
def test_a_silent_pulser_fails_the_preflight(robot, cell, seed: int) -> None:  # type: ignore[no-untyped-def]
    def silence(emu: EmulatedCell) -> None:
        emu.pulser.answer = lambda raw: ""  # type: ignore[method-assign]

    _failing(robot, cell, seed, Phase.PREFLIGHT, "pulser-receiver", mutate=silence)


@pytest.mark.parametrize("seed", SEEDS)
def test_a_controller_lost_mid_run_fails_that_step(robot, cell, seed: int) -> None:  # type: ignore[no-untyped-def]
    def cut(emu: EmulatedCell, devices: CellDevices, m: MeasuredObservation) -> None:
        if m.index == 4 + seed % 5:  # inside the coarse round (observations 3-11)
            asyncio.get_running_loop().create_task(emu.controller.close())

    # a link that stays lost: the run waits its reconnect budget, then fails the step
    # (the budget's own length is tests/test_resilience_reconnect.py's)
    _failing(robot, cell, seed, Phase.COARSE, "controller", during=cut, reconnect_budget_s=2.0)


@pytest.mark.parametrize("seed", SEEDS)
def test_a_digitizer_lost_mid_run_fails_and_the_arm_is_stopped(robot, cell, seed: int) -> None:  # type: ignore[no-untyped-def]
    def cut(emu: EmulatedCell, devices: CellDevices, m: MeasuredObservation) -> None:
        if m.index == 2 + seed % 6:  # the last taught face or inside the coarse round
            assert emu.digitizer is not None
            asyncio.get_running_loop().create_task(emu.digitizer.close())

    # A digitizer gone from the bus is silence (CAN has no link to lose): each pose's gate
    # request times out, is retried, the pose measured again, until the run's re-measure
    # budget is spent. A shorter request floor (0.2 s, not 0.5) shortens that wait only.
    _failing(robot, cell, seed, Phase.COARSE, "digitizer", during=cut, reconnect_budget_s=2.0,
             digitizer_request_timeout_s=0.2)


@pytest.mark.parametrize("seed", SEEDS)
def test_a_failed_check_writes_no_offset(robot, cell, seed: int) -> None:  # type: ignore[no-untyped-def]
    strict = cell.model_copy(update={"checks": cell.checks.model_copy(
        update={"max_offset_sigma_deg": 1e-6})})
    _failing(robot, strict, seed, Phase.VALIDATE, "offset sigma (deg)")


@pytest.mark.parametrize("seed", SEEDS)
async def test_cancel_stops_the_arm_and_writes_nothing(robot, cell, seed: int) -> None:  # type: ignore[no-untyped-def]
    # Modelled time up to observation 3 + seed; then the next move is stepped in real
    # time and the test's clock holds the arm at its first step; the cancel comes then:
    # a state, not a wall-clock window (tests/fakes/held_clock.py).
    async with emulated(robot, cell, 20 + seed) as (emu, devices):
        clock = HeldClock.install(emu.world)
        # not a test of the digitizer's watchdog (0.25 s of a quiet bus ends a burst):
        # a loaded machine must not fail the run before the point under test
        assert devices.digitizer is not None
        devices.digitizer.settings = dataclasses.replace(devices.digitizer.settings,
                                                         watchdog_s=10.0)
        moving_at_cancel: list[bool] = []

        def sink(m: MeasuredObservation) -> None:
            if m.index == 3 + seed:
                clock.hold_next_move()

        task = asyncio.create_task(run_calibration(robot, cell, devices, SHORT(seed),
                                                   sink=sink))
        held = asyncio.create_task(clock.held.wait())
        await asyncio.wait({task, held}, return_when=asyncio.FIRST_COMPLETED)
        assert held.done() and not task.done(), (
            "the run ended before its move was held:", task.exception() if task.done() else None)
        moving_at_cancel.append(emu.world.arm.moving)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        clock.release()
        assert moving_at_cancel == [True]  # the cancel did come in the middle of a move
        assert_left_safe(emu)


async def test_cancel_after_the_write_puts_the_old_correction_back(robot, cell) -> None:  # type: ignore[no-untyped-def]
    async with emulated(robot, cell, 31) as (emu, devices):
        task: asyncio.Task[Any] | None = None

        def progress(e: ProgressEvent) -> None:
            if e.phase == Phase.VERIFY and "point 3 of" in e.message and task is not None:
                task.cancel()

        task = asyncio.create_task(run_calibration(robot, cell, devices, SHORT(31),
                                                   progress=progress))
        with pytest.raises(asyncio.CancelledError):
            await task
        assert not emu.world.arm.moving
        assert emu.controller.version == 2  # written, then the old one restored
        assert np.all(emu.controller.correction == 0.0)


@pytest.mark.parametrize("seed", [33, 34])
@pytest.mark.parametrize("pass_", ["", "(the controller's own kinematics)"])
async def test_an_echo_lost_at_verification_puts_the_old_correction_back(  # type: ignore[no-untyped-def]
        robot, cell, pass_, seed) -> None:
    """The echo goes at a verification point after the write (the receiver's gain taken
    down to -20 dB behind the run's back, as a pulled probe cable would): the run fails at
    VERIFY, and the correction no verification passed is not left on the controller."""
    async with emulated(robot, cell, seed) as (emu, devices):
        def progress(e: ProgressEvent) -> None:
            if (e.phase == Phase.VERIFY and f"point {seed - 30} of" in e.message
                    and e.message.endswith(pass_)):
                emu.world.pulser["GN"] = "-20.0"

        with pytest.raises(CalibrationFailedError) as err:
            # (10 fine poses: a run that passes validation, so that it gets to write)
            await run_calibration(robot, cell, devices,
                                  RunOptions.for_cell(load_cell(), seed=seed, fine_poses=10),
                                  progress=progress)
        assert err.value.phase == Phase.VERIFY, err.value
        assert "no echo" in str(err.value), err.value
        assert "version 0's values restored as version 2" in str(err.value), err.value
        assert emu.controller.version == 2  # written, then the old one restored
        np.testing.assert_array_equal(emu.controller.correction, np.zeros(6))
        assert emu.controller.persisted_version == 0
        assert not emu.world.arm.moving


async def test_a_correction_not_stored_as_written_fails_the_run(robot, cell) -> None:  # type: ignore[no-untyped-def]
    """The controller stores J5 1e-4 deg off what the run wrote (tests/fakes/
    correction_faults.py, on the wire): the read-back refuses it, the run fails at APPLY
    naming the read-back, nothing is verified or persisted, the arm is left settled."""
    tamper = CorrectionTamperingProxy("127.0.0.1", 0)
    tamper.other_values = (0.0, 0.0, 0.0, 0.0, 1e-4, 0.0)
    async with emulated(robot, cell, 13, tamper=tamper) as (emu, devices):
        with pytest.raises(CalibrationFailedError) as err:
            await run_calibration(robot, cell, devices, SHORT(13))
        assert err.value.phase == Phase.APPLY, err.value
        assert "correction read back as version 1" in str(err.value), err.value
        # the values no check passed are not left on the controller: the former put back
        assert "version 0's values restored as version 2" in str(err.value), err.value
        assert tamper.tampered == 1 and emu.controller.version == 2
        np.testing.assert_array_equal(emu.controller.correction, np.zeros(6))
        assert emu.controller.persisted_version == 0  # never saved on the controller
        assert not emu.world.arm.moving


# ------------------------------------------------------------------ the steps alone
# What the run decides between the solve and the verification, each step given a result
# and a stand-in controller: the whole runs above reach these only through the emulated
# cell (a minute each), which cannot put a figure on each side of each limit.

def _before(version: int = 3, values: tuple[float, ...] = (1.0, -2.0, 0.5, 0.0, 0.0, 3.0)
            ) -> Correction:
    return Correction(version, 0, version, values, values)


class _Controller:
    """The controller's correction requests, recorded in order; `fails` names those
    that raise `error` (a device fault)."""

    def __init__(self, held: Correction, fails: tuple[str, ...] = (),
                 error: Exception | None = None) -> None:
        self.held = held
        self.fails = fails
        self.error = error or RobotConnectionError("controller: link lost")
        self.calls: list[tuple[Any, ...]] = []

    def _call(self, *call: Any) -> None:
        self.calls.append(call)
        if call[0] in self.fails:
            raise self.error

    async def read_correction(self) -> Correction:
        self._call("read")
        return self.held

    async def write_correction(self, values: Any) -> CorrectionWrite:
        self._call("write", tuple(float(v) for v in values))
        before, self.held = self.held, Correction(self.held.version + 1, 0,
                                                  self.held.persisted_version,
                                                  tuple(values), tuple(values))
        return CorrectionWrite(before, self.held)

    async def persist_correction(self) -> Correction:
        self._call("persist")
        self.held = dataclasses.replace(self.held, persisted_version=self.held.version)
        return self.held

    async def rollback_correction(self, to_version: int | None = None) -> Correction:
        self._call("rollback", to_version)
        self.held = Correction(self.held.version + 1, 0, self.held.persisted_version,
                               (0.0,) * 6, (0.0,) * 6)
        return self.held


def _steps(cell: CellConfig, robot: RobotModel, controller: Any = None, **checks: float
           ) -> Any:
    """A run's steps (calibration._Run) on `cell` with `checks` changed."""
    if checks:
        cell = cell.model_copy(update={"checks": cell.checks.model_copy(update=checks)})
    return _Run(robot, cell, CellDevices(controller, None, None),  # type: ignore[arg-type]
                RunOptions(), None, None, in_thread)


def _result(residuals: Any = (0.003, -0.004, 0.02), **kw: Any) -> CalibrationResult:
    """A result within the default checks; `kw` changes its figures."""
    base: dict[str, Any] = {
        "method": "exact", "offsets_deg": np.zeros(6), "offset_sigma_deg": np.full(6, 0.002),
        "residuals": np.tile(np.asarray(residuals, dtype=float), (30, 1)),
        "variance_factor": 1.5, "condition_number": 120.0,
        "offset_sigma_random_deg": np.full(6, 0.002),
        "offset_sigma_systematic_deg": np.zeros(6)}
    return CalibrationResult(**{**base, **kw})


def test_validate_reports_each_check_on_the_correction_as_it_will_be_written(
        robot, cell) -> None:  # type: ignore[no-untyped-def]
    """Each check's figure and limit, as the report shows them: the residuals' RMS per
    kind, the fit's figures, each joint's sigma, and each joint's correction as it will
    be written (the one held plus the offsets: beyond the limit in sum, not alone)."""
    run = _steps(cell, robot)
    sigma = np.array([0.001, 0.002, 0.003, 0.004, 0.005, 0.006])
    offsets = np.array([0.5, 0.5, -1.0, 0.0, 0.0, -4.0])
    checks = run.validate(_result(offset_sigma_deg=sigma), _before(), offsets)
    c = cell.checks
    want = {"residual RMS of the angles (deg)": (np.sqrt((0.003**2 + 0.004**2) / 2),
                                                 c.max_residual_rms_deg),
            "residual RMS of the water paths (mm)": (0.02, c.max_residual_rms_mm),
            "variance factor": (1.5, c.max_variance_factor),
            "condition number": (120.0, c.max_condition_number)}
    for j, new in enumerate([1.5, -1.5, -0.5, 0.0, 0.0, -1.0]):
        want[f"J{j + 1} offset sigma (deg)"] = (sigma[j], c.max_offset_sigma_deg)
        want[f"J{j + 1} new correction (deg)"] = (abs(new), c.max_correction_deg)
    assert {k.name: (pytest.approx(k.value, rel=1e-12), k.limit) for k in checks} == want
    assert len(checks) == len(want) and all(k.passed for k in checks)
    assert run.phase == Phase.VALIDATE


# Limits that are powers of two: a figure computed at its limit is exactly at it.
_AT = 2.0**-6


@pytest.mark.parametrize(("check", "limits", "figures"), [
    ("residual RMS of the angles (deg)", {"max_residual_rms_deg": _AT},
     lambda x: {"residuals": (x, -x, 0.0)}),
    ("residual RMS of the water paths (mm)", {"max_residual_rms_mm": _AT},
     lambda x: {"residuals": (0.0, 0.0, -x)}),
    ("variance factor", {"max_variance_factor": _AT}, lambda x: {"variance_factor": x}),
    ("condition number", {"max_condition_number": 2 + _AT},
     lambda x: {"condition_number": 2 + x}),
    ("J4 offset sigma (deg)", {"max_offset_sigma_deg": _AT},
     lambda x: {"offset_sigma_deg": np.where(np.arange(6) == 3, x, 0.0)}),
    ("J2 new correction (deg)", {"max_correction_deg": 4 * _AT},
     lambda x: {"offsets": np.array([0.0, 4 * x - 1.0, 0.0, 0.0, 0.0, -1.0])}),
    ("J6 new correction (deg)", {"max_correction_deg": 4 * _AT},
     lambda x: {"offsets": np.array([0.0, -1.0, 0.0, 0.0, 0.0, -4 * x - 1.0])}),
], ids=["angles-rms", "paths-rms", "variance-factor", "condition", "sigma-j4",
        "correction-j2", "correction-j6-negative"])
def test_validate_passes_a_figure_at_its_limit_and_refuses_it_just_above(
        robot, cell, check: str, limits: dict[str, float],
        figures: Callable[[float], dict[str, Any]]) -> None:  # type: ignore[no-untyped-def]
    """Each check alone: at its limit the run goes on, just above it the run fails at
    VALIDATE naming the check and saying nothing was written. (The correction checked is
    the one held, 1 deg on J2 and J6 here, plus the offsets: the offsets that take the
    held 1 deg back to 0 are not over the limit.)"""
    held = _before(values=(0.0, 1.0, 0.0, 0.0, 0.0, 1.0))
    run = _steps(cell, robot, **limits)
    for x, passes in ((_AT, True), (_AT * (1 + 1e-6), False)):
        f = figures(x)
        offsets = f.pop("offsets", np.zeros(6))
        result = _result(**f)
        if passes:
            checks = run.validate(result, held, offsets)
            assert next(k for k in checks if k.name == check).passed
            assert all(k.passed for k in checks)
        else:
            with pytest.raises(CalibrationFailedError) as err:
                run.validate(result, held, offsets)
            assert err.value.phase == Phase.VALIDATE
            failed = err.value.reason.removeprefix(
                "the identification does not meet the cell's checks: ")
            assert failed.endswith("; no correction was written"), err.value
            # that check alone, its figure above its limit
            assert failed.startswith(f"{check} ") and failed.count(";") == 1, err.value
            assert " > " in failed, err.value


def test_a_joint_the_tolerances_hide_is_checked_on_both_parts_and_named_once(
        robot, cell) -> None:  # type: ignore[no-untyped-def]
    """A joint whose sigma is mostly a stated tolerance's (J6: the squint out of plane)
    is checked on its measured part against max_offset_sigma_deg and on the tolerance's
    against max_tolerance_sigma_deg, each failing alone; the sentence naming it is noted
    once however often the run validates."""
    run = _steps(cell, robot)
    c = cell.checks
    sys_ = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.05])
    src = {"squint_out_of_plane": [float(v) for v in sys_]}

    def result(random_j6: float, sys_j6: float) -> CalibrationResult:
        rnd = np.where(np.arange(6) == 5, random_j6, 0.002)
        sy = np.where(np.arange(6) == 5, sys_j6, 0.0)
        return _result(offset_sigma_deg=np.hypot(rnd, sy), offset_sigma_random_deg=rnd,
                       offset_sigma_systematic_deg=sy, systematic_sources_deg=src)

    for _ in range(2):
        checks = {k.name: (k.value, k.limit) for k in run.validate(result(0.002, 0.05),
                                                                  _before(), np.zeros(6))}
    assert checks["J6 offset sigma (deg), measured"] == (0.002, c.max_offset_sigma_deg)
    assert checks["J6 offset sigma from the stated tolerances (deg)"] == (
        0.05, c.max_tolerance_sigma_deg)
    assert "J6 offset sigma (deg)" not in checks and "J5 offset sigma (deg)" in checks
    assert [n for n in run.notes if n.startswith("J6's zero is known to 0.05 deg")] == [
        n for n in run.notes if "J6" in n] and len(run.notes) == 1, run.notes
    for figures, failing in (((0.0101, 0.05), "J6 offset sigma (deg), measured"),
                             ((0.002, 0.301), "J6 offset sigma from the stated tolerances")):
        with pytest.raises(CalibrationFailedError, match=re.escape(failing)) as err:
            run.validate(result(*figures), _before(), np.zeros(6))
        assert err.value.reason.count(" > ") == 1, err.value


async def test_apply_writes_the_held_correction_plus_the_offsets(robot, cell) -> None:  # type: ignore[no-untyped-def]
    ctl = _Controller(_before())
    run = _steps(cell, robot, ctl)
    offsets = np.array([0.5, 0.5, -1.0, 0.25, 0.0, -4.0])
    written = await run.apply(offsets, _before())
    assert ctl.calls == [("write", (1.5, -1.5, -0.5, 0.25, 0.0, -1.0))]
    assert written == ctl.held and written.version == 4  # what the controller holds now
    assert run.phase == Phase.APPLY


async def test_persist_saves_or_puts_back_the_version_found() -> None:
    """A correction verified is saved; one the controller fails to save is not left
    there: the version the run found is restored (as a new version), and the run fails
    at APPLY saying so."""
    ctl = _Controller(dataclasses.replace(_before(4), persisted_version=3))
    saved = await _persist(ctl, _before(3))  # type: ignore[arg-type]
    assert ctl.calls == [("persist",)] and saved.persisted_version == 4
    ctl = _Controller(_before(4), fails=("persist",))
    with pytest.raises(CalibrationFailedError) as err:
        await _persist(ctl, _before(3))  # type: ignore[arg-type]
    assert ctl.calls == [("persist",), ("rollback", 3)]
    assert err.value.phase == Phase.APPLY
    assert "could not be saved" in str(err.value), err.value
    assert "version 3's values restored as version 5" in str(err.value), err.value


@pytest.mark.parametrize("phase", list(Phase))
async def test_a_failed_run_puts_back_what_it_found_only_once_it_may_have_written(
        robot, cell, phase: Phase) -> None:  # type: ignore[no-untyped-def]
    """After APPLY began (a write whose read-back failed, a lost link, a failed
    verification) the correction the run found is restored, as a new version; before it,
    nothing is asked of the controller."""
    ctl = _Controller(_before(4, (0.0,) * 6))  # another correction than the one found
    run = _steps(cell, robot, ctl)
    run.correction_before, run.phase = _before(3), phase
    said = await _restore_unverified(ctl, run)  # type: ignore[arg-type]
    if phase in (Phase.APPLY, Phase.VERIFY):
        assert ctl.calls == [("read",), ("rollback", 3)]
        assert said == "version 3's values restored as version 5"
    else:
        assert ctl.calls == [] and said is None


async def test_restore_undoes_only_what_differs_and_says_when_it_cannot(robot, cell) -> None:  # type: ignore[no-untyped-def]
    run = _steps(cell, robot)
    ctl = _Controller(_before(4))  # the values found, as a later version: nothing to undo
    assert await _restore(ctl, run) is None and ctl.calls == []  # type: ignore[arg-type]
    run.correction_before = _before(3)
    assert await _restore(ctl, run) is None  # type: ignore[arg-type]
    assert ctl.calls == [("read",)]
    for fails, error in ((("read",), RobotConnectionError("link lost")),
                         (("rollback",), RobotConnectionError("link lost")),
                         (("read",), OSError("no route to host"))):
        ctl = _Controller(_before(4, (0.0,) * 6), fails=fails, error=error)
        said = await _restore(ctl, run)  # type: ignore[arg-type]
        assert said is not None and said.startswith(
            "the controller's correction could not be put back to version 3"), said
        assert str(error) in said and "check it" in said, said
