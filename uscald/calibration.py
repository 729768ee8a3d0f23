"""A calibration run through the devices: pre-flight, teach, plan, acquire, solve,
validate, apply, verify.

The run is given the cell's configuration (the nominal robot, transducer, block, teach
poses, pulser settings and checks) and three device clients, and nothing else: every
reading comes over the wire, and nothing here imports the emulated cell
(tests/test_calibration.py holds it to that). The phases:

- **pre-flight**: every device answers; the robot is powered, in remote (auto) mode,
  not e-stopped and free to move; the water temperature (the pulser-receiver's probe)
  is within the configured range; the pulser settings are written and read back; the
  teach poses lie inside the joint limits; the controller's correction is read (it is
  kept, and the new one is written on top of it); and an echo is found at the first
  taught face (the first echo-peak search; none in the whole cone fails the run here).
- **teach**: the other taught faces, each search predicted from a provisional zero
  fitted to the observations so far (identification.sequential).
- **coarse** and **fine**: the core's Ds-optimal plans (uscald.planning, the same as
  the twin's procedure), each pose re-predicted from the latest provisional zero before
  the arm moves, so that the searches after the first few only refine.
- **solve**: the exact identification of all observations.
- **validate**: residual RMS, variance factor, condition number, each offset's sigma and
  the new correction's size against the cell's checks; any failure fails the run and
  nothing is written.
- **deploy**: the deployable offsets over the cell's scan volume (uscald.deployment):
  the ones the controller's nominal kinematics reaches it best with, written by default
  (the cell config's `correction`), the identified ones kept beside them.
- **apply**: the new correction (the previous one plus the offsets written) written to the
  controller, verified by read-back (devices.controller); skipped in a dry run.
- **verify**: the paper's 20 points on a plane 30 mm above the top face (section 5.2):
  with the correction applied, the arm goes to each point with the beam at the face and
  the water path is measured; the height error is the measured path less the one the
  identified cell predicts, and the echo's amplitude against the normal-incidence one
  says whether the beam is still normal. In a dry run the deviation is predicted from
  the offsets' sigmas instead. A verification over the limit rolls the correction back.

Each observation reaches the sink the moment it is taken; progress goes out as phase
and fraction. Any failure, and cancellation, stops the arm and leaves it settled before
the run ends; no offset is written unless validation passed.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import math
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field, replace
from enum import StrEnum
from typing import Any

import numpy as np

from uscald.config import CellConfig, TeachPose
from uscald.deployment import Deployment, ScanVolumeError, deployable_offsets, sample_scan_poses
from uscald.devices.controller import Correction, StaubliController
from uscald.devices.digitizer import Digitizer
from uscald.devices.pulser import PulserReceiver
from uscald.devices.retry import (
    RECONNECT_BUDGET_S,
    RECONNECTS_PER_RUN,
    REMEASURE_BUDGET,
    link_lost,
    transient,
)
from uscald.errors import DeviceError, NoEchoError, UscaldError
from uscald.geometry import CalibrationBlock, TransducerMount
from uscald.identification.exact import beam_sentence, identify, predicted_height_sigma_mm
from uscald.identification.first_order import taylor_step_offsets
from uscald.identification.model import IdentificationOptions
from uscald.identification.observations import (
    JOINT_NAMES,
    CalibrationResult,
    IdentificationError,
    Observation,
)
from uscald.identification.sequential import (
    Prediction,
    Prior,
    ProvisionalZero,
    predict_normal_incidence,
    provisional_zero,
)
from uscald.identification.weighting import identify_weighted
from uscald.kinematics import Array, JointLimitError, RobotModel
from uscald.offload import Offload, in_thread
from uscald.planning import EXTENDED_FINE, SINGULAR_COS_J5, PlanSettings, plan_poses
from uscald.procedure import COARSE, FINE
from uscald.protocols.simple_message import RobotStatus
from uscald.search import (
    BEAM_WIDTH_WARNING,
    PROFILE_SPAN,
    Budget,
    EchoPeak,
    EchoSearch,
    SearchSettings,
)
from uscald.verification import (
    calibrated_robot,
    estimated_block,
    joint_sag_deg,
    top_face,
    verification_plan,
)

log = logging.getLogger("uscald.calibration")


class Phase(StrEnum):
    PREFLIGHT = "preflight"
    TEACH = "teach"
    COARSE = "coarse"
    FINE = "fine"
    SOLVE = "solve"
    VALIDATE = "validate"
    APPLY = "apply"
    VERIFY = "verify"
    CHECK = "check"  # a zero check's poses (uscald.check)


class CalibrationFailedError(UscaldError):
    """The run stopped at `phase`; the message says why and what to check."""

    def __init__(self, phase: Phase, message: str) -> None:
        super().__init__(f"{phase.value}: {message}")
        self.phase = phase
        self.reason = message

    def __reduce__(self) -> tuple[Any, ...]:  # raised in a worker process (uscald.offload)
        return (type(self), (self.phase, self.reason))


@dataclass(frozen=True)
class CellDevices:
    """The three device clients a run is given, opened and connected."""

    controller: StaubliController
    pulser: PulserReceiver
    digitizer: Digitizer


# The extended fine round through the devices. With factory D-H errors in the truth, 45
# poses leave the block-frame deviation at the verification points up to 0.12 mm (the
# length scale and the parallel joints' d are pinned by the D-H lengths fixed at nominal,
# and fewer poses keep fewer of them); with 66 the largest over 20 seeds is 0.087 mm, for
# 53 s more robot time (median; benchmarks/device_accuracy.py at each count).
EXTENDED_FINE_POSES = 66


def identification_options(cell: CellConfig) -> IdentificationOptions:
    """The identification the cell config asks for (`[identification] model`), told the
    tolerances the cell states: both squints estimated with the certificate's as their
    priors (the beam's direction calibrated with the zero: docs/method.md, section 13),
    the block's yaw as a systematic term and, when the block is levelled only within a
    tolerance, the levelling estimated."""
    t = cell.transducer
    return IdentificationOptions(
        extended=cell.identification.model == "extended",
        estimate_block_tilt=("x", "y") if cell.block.levelling_tol_deg > 0 else (),
        estimate_squint_out_of_plane=t.squint_out_of_plane_tol_deg > 0,
        squint_out_of_plane_tol_deg=t.squint_out_of_plane_tol_deg,
        squint_in_plane_tol_deg=t.squint_in_plane_tol_deg,
        block_yaw_tol_deg=cell.block.yaw_tol_deg,
        offset_prior_deg=cell.checks.max_zero_error_deg,
        estimate_compliance=tuple(cell.identification.compliance_joints)
        if cell.identification.model == "extended" else (),
        estimate_lost_motion=(1, 2, 3, 4, 5, 6)
        if cell.identification.model == "extended" and cell.identification.lost_motion
        else (),
    )


# What would observe a joint's zero that a stated tolerance hides from these
# measurements, by the tolerance's source (identification.exact's systematic sources).
_OBSERVED_BY = {
    "squint_out_of_plane": "the beam's out-of-plane squint measured (the transducer turned "
                           "180 deg in its holder and the faces measured again: a reversal; "
                           "the holder indexed on the flange turns about joint 6's own axis "
                           "and cannot) or a tighter certificate "
                           "(transducer.squint_out_of_plane_tol_deg)",
    "block_tilt_z": "the block's yaw measured against the base (a dial indicator along a "
                    "vertical face, the arm moved along base x) and a tighter "
                    "block.yaw_tol_deg, or the block pinned in a fixture that holds it",
}


def tolerance_limited_joints(result: CalibrationResult, limit_deg: float) -> dict[int, str]:
    """Joints (0-based) whose zero the stated tolerances leave unknown beyond `limit_deg`,
    each with a sentence naming the tolerance, its share and what would observe it."""
    sys = result.offset_sigma_systematic_deg
    out: dict[int, str] = {}
    if len(sys) < 6:  # a result without the split (the first-order step)
        return out
    for j in range(6):
        if not sys[j] > limit_deg:
            continue
        shares = {k: abs(v[j]) for k, v in result.systematic_sources_deg.items()}
        top = max(shares, key=lambda k: shares[k]) if shares else ""
        remedy = _OBSERVED_BY.get(top, f"the parameter {top!r} measured or its tolerance "
                                  "tightened")
        out[j] = (f"{JOINT_NAMES[j]}'s zero is known to {sys[j]:.3g} deg (1 sigma) only: the "
                  f"stated tolerance of {top.replace('_', ' ')} hides it from these "
                  f"measurements (the measured part: "
                  f"{result.offset_sigma_random_deg[j]:.2g} deg); to observe it: {remedy}")
    return out


@dataclass(frozen=True)
class RunOptions:
    dry_run: bool = False  # write no correction; the verification is predicted
    seed: int = 0  # of the pose plans
    search: SearchSettings = field(default_factory=SearchSettings)
    coarse: PlanSettings = COARSE
    fine: PlanSettings = FINE
    identification: IdentificationOptions = field(default_factory=IdentificationOptions)
    verification_pulses: int = 16
    # a device link lost during a search: how long the run waits for it to answer again
    # (per outage) before it fails, naming it (uscald.devices.retry)
    reconnect_budget_s: float = RECONNECT_BUDGET_S

    @classmethod
    def for_cell(cls, cell: CellConfig, *, fine_poses: int | None = None,
                 **kw: Any) -> RunOptions:
        """The options the cell config asks for: its identification (extended or
        offsets only) and that identification's fine plan, `fine_poses` poses if given.

        The extended plan (planning.EXTENDED_FINE: its spread, the full roll, the D-H
        deltas in the information) with EXTENDED_FINE_POSES poses: the echo-peak search
        finds normal incidence to ~0.002 deg, five times better than the twin's ideal
        search draws (0.01 deg, for which EXTENDED_FINE takes 90), and each pose costs
        robot time (benchmarks/device_accuracy.py; docs/method.md, section 11)."""
        ident = identification_options(cell)
        fine = (replace(EXTENDED_FINE, n_poses=EXTENDED_FINE_POSES) if ident.extended
                else FINE)
        if fine_poses is not None:
            fine = replace(fine, n_poses=fine_poses)
        return cls(identification=ident, fine=fine, **kw)

    @property
    def steering(self) -> IdentificationOptions:
        """The fits that only steer the run (the provisional zero, the coarse fit): the
        offsets with the mount's and the block's unknowns, no chi-square test (the final
        identification runs them all)."""
        return replace(self.identification, extended=False, gross_error_alpha=0.0,
                       estimate_compliance=(), estimate_lost_motion=())


@dataclass(frozen=True)
class ProgressEvent:
    phase: Phase
    fraction: float  # of the whole run, 0..1
    message: str


@dataclass(frozen=True)
class MeasuredObservation:
    phase: Phase
    index: int
    peak: EchoPeak


@dataclass(frozen=True)
class Check:
    name: str
    value: float
    limit: float

    @property
    def passed(self) -> bool:
        return bool(math.isfinite(self.value) and self.value <= self.limit)

    def describe(self) -> str:
        return f"{self.name} {self.value:.4g} {'<=' if self.passed else '>'} {self.limit:.4g}"


@dataclass
class Verification:
    measured: bool  # False: predicted (dry run)
    points: int
    height_error_mm: Array  # (n,) measured less predicted water path (or 2-sigma predicted)
    amplitude_ratio: Array  # (n,) echo amplitude / normal-incidence amplitude (measured)
    max_abs_height_error_mm: float
    passed: bool
    # Measured after a real apply, beside the heights above (the calibrated model's joints,
    # compensated: what the cell gets when it sends joints uscald computed): the same
    # points as the cell's Cartesian programs reach them, the controller's own nominal
    # inverse kinematics with the correction written and no sag compensated (issue 15).
    # Not what the run's pass/fail is judged on: the deployable offsets cannot take out
    # the D-H deltas, whose share over the scan volume is the deployment's residual.
    nominal_height_error_mm: Array | None = None

    @property
    def nominal_max_abs_height_error_mm(self) -> float | None:
        h = self.nominal_height_error_mm
        return None if h is None else float(np.max(np.abs(h)))


@dataclass
class CalibrationRun:
    result: CalibrationResult
    peaks: list[EchoPeak]
    checks: list[Check]
    budget: Budget
    correction_before: Correction
    correction_written: Correction | None
    verification: Verification | None
    water_temperature_c: float
    weights: IdentificationOptions  # with the sigmas estimated from the residuals
    missed: int = 0
    notes: list[str] = field(default_factory=list)
    # The paper's first-order step on the same observations, beside the exact result
    # (identification.first_order.taylor_step_offsets); for comparison, never applied.
    first_order_offsets_deg: Array | None = None
    # The deployable offsets over the cell's scan volume (uscald.deployment), and the
    # offsets the correction takes (written, or proposed in a dry run): the deployable
    # ones, or the identified ones where the cell config says `correction = "identified"`.
    deployment: Deployment | None = None
    correction_offsets_deg: Array | None = None

    @property
    def observations(self) -> list[Observation]:
        return [p.observation() for p in self.peaks]


# ---------------------------------------------------------- offloaded (uscald.offload:
# plain functions of plain data, run in the daemon's worker process)
def check_reach(robot: RobotModel, cell: CellConfig, mount: TransducerMount,
                block: CalibrationBlock, steering: IdentificationOptions, prior: Prior) -> None:
    """Before any motion: from each taught pose, the configured face must be where the
    beam can find it, allowing for the worst zero error (3 sigma of the prediction)."""
    z = provisional_zero(robot, mount, block, [], steering, prior)
    m = mount
    for t in cell.teach:
        name = block.face_name(t.face)
        p = predict_normal_incidence(robot, mount, block, z, np.array(t.joints_deg), t.face)
        if p is None:
            raise CalibrationFailedError(
                Phase.PREFLIGHT, f"face {name} is out of reach: the wrist cannot aim the "
                "beam at it from its taught pose; check the block's position in the cell "
                "config and the taught poses")
        k = 3.0 * p.water_path_sigma_mm
        hit = p.face_point_mm + p.water_path_mm * p.beam
        off_face = not block.on_face(t.face, hit, margin_mm=-k)
        if off_face or not (m.water_path_min_mm - k <= p.water_path_mm
                            <= m.water_path_max_mm + k):
            where = ("the beam would miss the face" if off_face else
                     f"the face is {p.water_path_mm:.0f} mm away along the beam")
            raise CalibrationFailedError(
                Phase.PREFLIGHT,
                f"face {name} is out of reach from its taught pose: {where}, beyond what "
                f"the worst zero error ({cell.checks.max_zero_error_deg:g} deg) and "
                f"the transducer's range [{m.water_path_min_mm:g}, "
                f"{m.water_path_max_mm:g}] mm allow; check the block's position in the "
                "cell config and the taught poses")


def teach_order(robot: RobotModel, teach: list[TeachPose], mount: TransducerMount,
                block: CalibrationBlock, steering: IdentificationOptions,
                prior: Prior) -> list[TeachPose]:
    """The taught poses, the one the zero's uncertainty moves least first: its search
    has the smallest cone, and what it finds narrows the others'."""
    z = provisional_zero(robot, mount, block, [], steering, prior)

    def spread(t: TeachPose) -> float:
        p = predict_normal_incidence(robot, mount, block, z, np.array(t.joints_deg), t.face)
        return math.inf if p is None else p.direction_sigma_deg

    return sorted(teach, key=spread)


def predicted(robot: RobotModel, mount: TransducerMount, block: CalibrationBlock,
              observations: list[Observation], steering: IdentificationOptions, prior: Prior,
              q_deg: Array, face: int) -> tuple[ProvisionalZero, Prediction | None]:
    """The provisional zero from the observations so far, and where it predicts normal
    incidence on `face` near `q_deg` (None: the wrist cannot aim the beam there): one
    offloaded call, one round trip to the daemon's worker."""
    z = provisional_zero(robot, mount, block, observations, steering, prior)
    return z, predict_normal_incidence(robot, mount, block, z, q_deg, face)


Sink = Callable[[MeasuredObservation], None]
ProgressSink = Callable[[ProgressEvent], None]


class _Run:
    def __init__(self, robot: RobotModel, cell: CellConfig, devices: CellDevices,
                 options: RunOptions, sink: Sink | None, progress: ProgressSink | None,
                 offload: Offload) -> None:
        self.robot = robot
        # every CPU-heavy call (fits, plans, the search's inverse kinematics) goes
        # through it: off the event loop, in the daemon off its interpreter too
        self.offload = offload
        self.cell = cell
        self.dev = devices
        self.opt = options
        self.sink = sink or (lambda _o: None)
        self.say = progress or (lambda _e: None)
        self.mount: TransducerMount = cell.transducer.to_mount()
        self.block: CalibrationBlock = cell.block.to_block()
        self.peaks: list[EchoPeak] = []
        self.phase = Phase.PREFLIGHT
        self.missed = 0
        self.total = len(cell.teach) + options.coarse.n_poses + options.fine.n_poses
        self.prior = Prior(offset_deg=cell.checks.max_zero_error_deg / math.sqrt(3.0))
        self.search: EchoSearch | None = None
        self.correction_before: Correction | None = None
        self.notes: list[str] = []
        self.remeasured = 0  # poses measured again after a transient fault (the budget's)
        self.scan_deg: Array | None = None  # the scan volume's poses (preflight)
        self.profile_first = True  # measure the beam across the first peak (_check_beam)
        self.reconnects = 0  # device links lost during a search and back in time
        self.written: Correction | None = None  # the correction written (apply)
        self.verification: Verification | None = None  # measured, as far as it got
        joints = options.identification.estimate_compliance
        if joints and robot.gravity is not None:
            # the arm's stated stiffness: the nominal sag of the joints estimated, their
            # estimate's start and its prior
            c0 = robot.gravity.nominal_compliance_deg_knm()
            options = replace(options, identification=replace(
                options.identification, compliance_nominal_deg_knm=tuple(
                    float(c0[j]) if j + 1 in joints else 0.0 for j in range(6)),
                compliance_tol=robot.gravity.stiffness_tol))
            self.opt = options
        elif joints:
            options = replace(options, identification=replace(
                options.identification, estimate_compliance=()))
            self.opt = options
            self.notes.append(f"the robot model {robot.name!r} has no masses: the joints' "
                              "compliance is not estimated")
        self.weights: IdentificationOptions = options.identification

    def observations(self) -> list[Observation]:
        return [p.observation() for p in self.peaks]

    # ---------------------------------------------------------- reporting
    def progress(self, message: str, fraction_of_phase: float = 0.0) -> None:
        done = min(len(self.peaks) + self.missed, self.total)
        f = 0.02 + 0.88 * done / self.total
        if self.phase in (Phase.SOLVE, Phase.VALIDATE, Phase.APPLY, Phase.VERIFY):
            f = 0.9 + 0.1 * fraction_of_phase
        self.say(ProgressEvent(self.phase, min(f, 1.0), message))

    def _took(self, peak: EchoPeak) -> None:
        self.peaks.append(peak)
        self.sink(MeasuredObservation(self.phase, len(self.peaks) - 1, peak))

    # ---------------------------------------------------------- phases
    async def devices_ready(self) -> float:
        """The pre-flight's device checks: every device answers, the robot may move, the
        water is within range (returned, degC), the pulser settings written."""
        self.phase = Phase.PREFLIGHT
        self.progress("checking the devices")
        ctl, pul = self.dev.controller, self.dev.pulser
        await ctl.version()
        problems = _status_problems(await ctl.get_status())
        if problems:
            raise CalibrationFailedError(Phase.PREFLIGHT, f"{ctl.where}: " + "; ".join(problems))
        temp = float(await pul.query("WT"))
        lo, hi = self.cell.checks.water_temperature_range_c
        if not lo <= temp <= hi:
            raise CalibrationFailedError(
                Phase.PREFLIGHT,
                f"water temperature {temp:.1f} degC (probe on {pul.where}) is outside the "
                f"range [{lo:g}, {hi:g}] degC this cell is calibrated in: let the tank "
                "settle or check the probe")
        await pul.configure(self.cell.pulser.commands())
        return temp

    async def start_search(self, temp: float) -> None:
        """The echo search over the devices, its gate over the transducer's range."""
        self.search = EchoSearch(
            self.robot, self.mount, self.block, self.dev.controller, self.dev.pulser,
            self.dev.digitizer,
            settings=replace(self.opt.search,
                             expected_echo_pct=self.cell.pulser.expected_echo_pct),
            water_temperature_c=temp, gain_db=self.cell.pulser.gain_db,
            prf_hz=float(self.cell.pulser.prf_hz), probe=self.cell.transducer.probe.to_spec(),
            offload=self.offload)
        await self.search.set_gate(self.mount.water_path_min_mm, self.mount.water_path_max_mm)

    async def preflight(self) -> tuple[float, Correction]:
        temp = await self.devices_ready()
        for t in self.cell.teach:
            bad = self.robot.limit_violations(np.array(t.joints_deg))
            if bad:
                raise CalibrationFailedError(
                    Phase.PREFLIGHT, f"teach pose of face {t.face}: {'; '.join(bad)}")
            j5 = t.joints_deg[4]
            if abs(math.cos(math.radians(j5))) < SINGULAR_COS_J5:
                raise CalibrationFailedError(
                    Phase.PREFLIGHT,
                    f"teach pose of face {t.face}: J5 = {j5:.1f} deg is within "
                    f"{math.degrees(math.asin(SINGULAR_COS_J5)):.1f} deg of the wrist "
                    "singularity (J5 = +-90 deg), where the search cannot tilt the beam: "
                    "teach it again with the wrist bent further")
        await self.offload(check_reach, self.robot, self.cell, self.mount, self.block,
                           self.opt.steering, self.prior)
        try:
            # the cell's scan volume, before any motion: a volume out of reach is the
            # config's fault, found before the arm moves
            self.scan_deg = await self.offload(
                sample_scan_poses, self.robot, self.mount, self.cell.scan_volume_of())
        except ScanVolumeError as exc:
            raise CalibrationFailedError(Phase.PREFLIGHT, str(exc)) from None
        corr = await self.dev.controller.read_correction()
        await self.start_search(temp)
        return temp, corr

    async def zero(self) -> ProvisionalZero:
        return await self.offload(provisional_zero, self.robot, self.mount, self.block,
                                  self.observations(), self.opt.steering, self.prior)

    async def aim(self, q_deg: Array, face: int) -> tuple[ProvisionalZero, Prediction | None]:
        """The zero the search is aimed with and where it predicts normal incidence on
        `face` near `q_deg`. The fits run off the event loop: the device links
        (heartbeat, state stream) and a service's requests keep being served meanwhile."""
        return await self.offload(predicted, self.robot, self.mount, self.block,
                                  self.observations(), self.opt.steering, self.prior,
                                  q_deg, face)

    async def measure(self, q_deg: Array, face: int, *, required: bool,
                      taught: bool = False) -> EchoPeak | None:
        """One observation: predicted from the provisional zero, found by the search. At a
        taught pose the search first looks where the echo was taught."""
        assert self.search is not None
        z, pred = await self.aim(q_deg, face)
        name = self.block.face_name(face)
        why = None
        if pred is None:
            why = f"face {name}: the wrist cannot aim the beam at it from {np.round(q_deg, 2)}"
        elif self.robot.limit_violations(pred.joints_deg):
            why = (f"face {name}: the predicted pose is outside the joint limits: "
                   + "; ".join(self.robot.limit_violations(pred.joints_deg)))
        elif not (self.mount.water_path_min_mm <= pred.water_path_mm
                  <= self.mount.water_path_max_mm) and pred.water_path_sigma_mm < 10.0:
            why = (f"face {name}: predicted water path {pred.water_path_mm:.1f} mm is outside "
                   f"the transducer's range [{self.mount.water_path_min_mm:g}, "
                   f"{self.mount.water_path_max_mm:g}] mm")
        try:
            if why is not None:
                raise NoEchoError(why)
            assert pred is not None
            # the run's first peak: measure the beam across it
            profile = self.profile_first and not self.peaks
            peak = await self._find_peak_again(face, pred, z.offsets_deg,
                                               q_deg if taught else None, profile)
            if profile:
                self._check_beam(peak)
        except NoEchoError as exc:
            if required:
                raise CalibrationFailedError(self.phase, str(exc)) from None
            self.missed += 1
            log.warning("%s: skipped: %s", self.phase.value, exc)
            return None
        self._took(peak)
        return peak

    async def _find_peak_again(self, face: int, pred: Any, zero_deg: Array,
                               first_look: Array | None, profile: bool = False) -> EchoPeak:
        """The search at this pose; one failed for a transient reason is run again at
        the same pose (the arm stopped first), up to REMEASURE_BUDGET per run, each in
        the run's notes (its record and report). One whose device link was lost waits
        for the devices to answer again (the arm stopped meanwhile: the controller stops
        it when its client goes, PROTOCOL.md) within the reconnect budget, then is run
        again at this pose, each reconnect in the notes too; a link not back in time
        fails the run, naming it."""
        assert self.search is not None
        while True:
            try:
                return await self.search.find_peak(face, pred, zero_deg, first_look=first_look,
                                                   profile=profile)
            except DeviceError as exc:
                failure = exc
            if link_lost(failure) is None:
                if not transient(failure) or self.remeasured >= REMEASURE_BUDGET:
                    raise failure
                self.remeasured += 1
                note = (f"{self.phase.value}: observation {len(self.peaks)} "
                        f"(face {self.block.face_name(face)}) measured again after a "
                        f"transient fault ({self.remeasured} of {REMEASURE_BUDGET} per run): "
                        f"{failure}")
                self.notes.append(note)
                log.warning("%s", note)
                try:
                    await self.dev.controller.stop()  # a stop that fails: not transient
                    continue
                except DeviceError as exc:  # ... unless its link was lost: waited for
                    if link_lost(exc) is None:
                        raise
                    failure = exc
            device = link_lost(failure)
            assert device is not None
            await self._reconnect(device, failure, face)

    async def _reconnect(self, device: str, exc: DeviceError, face: int) -> None:
        """Wait for the devices to answer again after `device`'s link was lost: the
        controller reconnected, the arm stopped and its state as the preflight wants it,
        the pulser and the digitizer answering (the gate in force sent again), within
        `reconnect_budget_s`; a note says how long it took. Raises CalibrationFailedError
        naming the device if not back in time, or once RECONNECTS_PER_RUN are used."""
        assert self.search is not None
        budget = self.opt.reconnect_budget_s
        where = f"observation {len(self.peaks)} (face {self.block.face_name(face)})"
        if self.reconnects >= RECONNECTS_PER_RUN:
            raise CalibrationFailedError(
                self.phase, f"{device} link lost at {where} for the "
                f"{self.reconnects + 1}th time in this run (at most {RECONNECTS_PER_RUN} "
                f"reconnects per run): {exc}")
        log.warning("%s: %s link lost at %s: %s; waiting up to %g s for it", self.phase.value,
                    device, where, exc, budget)
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        deadline = t0 + budget
        last: BaseException = exc
        while True:
            left = deadline - loop.time()
            if left <= 0:
                raise CalibrationFailedError(
                    self.phase, f"{device} link lost at {where} and not back within "
                    f"{budget:g} s (the reconnect budget): {last}")
            try:
                await asyncio.wait_for(self._devices_answer(), left)
                break
            except (DeviceError, OSError, TimeoutError) as again:
                last = again if str(again) else last  # (wait_for's own timeout says nothing)
                await asyncio.sleep(min(0.2, max(deadline - loop.time(), 0.0)))
        self.reconnects += 1
        note = (f"{self.phase.value}: {where}: {device} link lost ({exc}); back after "
                f"{loop.time() - t0:.1f} s (reconnect {self.reconnects} of at most "
                f"{RECONNECTS_PER_RUN} per run), the arm stopped meanwhile; the pose "
                "measured again")
        self.notes.append(note)
        log.warning("%s", note)

    async def _devices_answer(self) -> None:
        """Every device answers again: the controller (reconnected by its next call) stops
        the arm and reports a state it may move in, the pulser gives the water
        temperature, the digitizer takes the gate in force (a new reader if its last one
        stopped). A state the preflight refuses fails the run: not a link to wait for."""
        assert self.search is not None
        ctl = self.dev.controller
        await ctl.stop()
        for _ in range(50):  # settled first: a stopping arm says no motion is possible
            st = await ctl.get_status()
            if st.in_motion != 1:
                break
            await asyncio.sleep(0.02)
        problems = _status_problems(st)
        if problems:
            raise CalibrationFailedError(self.phase, f"{ctl.where}: after reconnecting: "
                                         + "; ".join(problems))
        await self.dev.pulser.query("WT")
        if self.search.gate is not None:
            await self.dev.digitizer.configure_gate(self.search.gate)

    def _check_beam(self, peak: EchoPeak) -> None:
        """The beam measured across the first peak against the configured probe's: more
        than BEAM_WIDTH_WARNING apart, the probe's certificate (or the probe fitted) is
        not the one configured, and the search is tuned to the wrong beam."""
        assert self.search is not None
        expected = self.search.beam_width_deg(peak.water_path_mm)
        got = peak.beam_width_deg
        p = self.cell.transducer.probe
        what = (f"{p.frequency_mhz:g} MHz, {p.diameter_mm:g} mm"
                + ("" if p.focal_mm is None else f", focused at {p.focal_mm:g} mm"))
        if got is None:
            self.notes.append(f"beam profile at the first peak: the echo did not fall to half "
                              f"within +-{PROFILE_SPAN * expected:.2f} deg (the configured "
                              f"probe, {what}, expects {expected:.2f} deg): check "
                              "[transducer.probe]")
        elif abs(got / expected - 1.0) > BEAM_WIDTH_WARNING:
            self.notes.append(f"beam profile at the first peak: -6 dB width {got:.2f} deg where "
                              f"the configured probe ({what}) expects {expected:.2f} deg at "
                              f"{peak.water_path_mm:.0f} mm: check [transducer.probe]")
        if self.notes and self.notes[-1].startswith("beam profile"):
            log.warning("%s", self.notes[-1])

    async def teach(self) -> list[Observation]:
        taught: list[Observation] = []
        for i, t in enumerate(await self.offload(teach_order, self.robot, self.cell.teach,
                                                 self.mount, self.block, self.opt.steering,
                                                 self.prior)):
            self.phase = Phase.PREFLIGHT if i == 0 else Phase.TEACH
            self.progress(f"finding the echo of face {self.block.face_name(t.face)} "
                          f"({i + 1} of {len(self.cell.teach)} taught poses)")
            peak = await self.measure(np.array(t.joints_deg), t.face, required=True,
                                      taught=True)
            assert peak is not None
            taught.append(peak.observation())
        return taught

    async def round(self, phase: Phase, settings: PlanSettings, taught: list[Observation],
                    measured: tuple[Observation, ...], prior_deg: Array) -> None:
        self.phase = phase
        plan = await self.offload(
            functools.partial(plan_poses, measured=measured, prior_offsets_deg=prior_deg),
            self.robot, self.mount, self.block, taught, settings, self.opt.steering)
        for i, pose in enumerate(plan.poses):
            self.progress(f"pose {i + 1} of {len(plan.poses)}")  # the phase is its own field
            await self.measure(pose.joints_deg, pose.face, required=False)

    async def solve(self) -> CalibrationResult:
        self.phase = Phase.SOLVE
        self.progress(f"identifying from {len(self.observations())} observations")
        try:
            # The sigmas of the angles and the water paths estimated with the offsets:
            # the search's precision and the arm's repeatability, not assumed ones.
            result, self.weights = await self.offload(
                identify_weighted, self.robot, self.mount, self.block,
                self.observations(), self.opt.identification)
            return result
        except IdentificationError as exc:
            raise CalibrationFailedError(Phase.SOLVE, str(exc)) from None

    def validate(self, result: CalibrationResult, before: Correction,
                 offsets_deg: Array) -> list[Check]:
        """The cell's checks; the correction's size is checked as it will be written
        (the previous one plus `offsets_deg`)."""
        self.phase = Phase.VALIDATE
        self.progress("validating", 0.2)
        c = self.cell.checks
        res = result.residuals
        new = np.array(before.values_deg) + offsets_deg
        checks = [
            Check("residual RMS of the angles (deg)",
                  float(np.sqrt(np.mean(res[:, :2] ** 2))), c.max_residual_rms_deg),
            Check("residual RMS of the water paths (mm)",
                  float(np.sqrt(np.mean(res[:, 2] ** 2))), c.max_residual_rms_mm),
            Check("variance factor", result.variance_factor, c.max_variance_factor),
            Check("condition number", result.condition_number, c.max_condition_number),
        ]
        limited = tolerance_limited_joints(result, c.max_offset_sigma_deg)
        beam = result.beam
        if beam is not None and not beam.zero_determined:
            # Joint 6's zero alone is the squint's certificate's; what the deployment, the
            # compensated targets and the correction use is joint 6 for the beam (the
            # combination, CalibrationResult.for_beam): checked, and refused where the
            # beam's direction itself is undetermined (docs/method.md, section 13).
            limited[5] = beam_sentence(beam)
        for j, name in enumerate(JOINT_NAMES):
            if j == 5 and beam is not None and not beam.zero_determined:
                checks.append(Check(f"{name} offset for the beam sigma (deg), with the "
                                    "squint", float(result.for_beam().offset_sigma_deg[5]),
                                    c.max_offset_sigma_deg))
            elif j in limited:
                checks.append(Check(f"{name} offset sigma (deg), measured",
                                    float(result.offset_sigma_random_deg[j]),
                                    c.max_offset_sigma_deg))
                checks.append(Check(f"{name} offset sigma from the stated tolerances (deg)",
                                    float(result.offset_sigma_systematic_deg[j]),
                                    c.max_tolerance_sigma_deg))
            else:
                checks.append(Check(f"{name} offset sigma (deg)",
                                    float(result.offset_sigma_deg[j]), c.max_offset_sigma_deg))
        for sentence in limited.values():
            if sentence not in self.notes:
                self.notes.append(sentence)
        for j, name in enumerate(JOINT_NAMES):
            checks.append(Check(f"{name} new correction (deg)", float(abs(new[j])),
                                c.max_correction_deg))
        failed = [k for k in checks if not k.passed]
        if failed:
            raise CalibrationFailedError(
                Phase.VALIDATE, "the identification does not meet the cell's checks: "
                + "; ".join(k.describe() for k in failed) + "; no correction was written")
        return checks

    async def apply(self, offsets_deg: Array, before: Correction) -> Correction:
        self.phase = Phase.APPLY
        self.progress("writing the correction", 0.4)
        new = np.array(before.values_deg) + offsets_deg
        written = await self.dev.controller.write_correction(new)
        self.written = written.written
        return written.written

    async def apply_verified(self, result: CalibrationResult, offsets_deg: Array,
                             before: Correction) -> tuple[Correction, Verification]:
        """Write the correction (`before` plus `offsets_deg`), measure the verification
        through the devices, and save the correction on the controller once it passed;
        one over the limit is rolled back (the version before restored as a new one) and
        fails. The run's own last phases, and the daemon's apply (CorrectionApply)."""
        await self.apply(offsets_deg, before)
        verification = await self.verify(result, applied=True, held_deg=offsets_deg)
        if not verification.passed:
            back = await self.dev.controller.rollback_correction(to_version=before.version)
            raise CalibrationFailedError(
                Phase.VERIFY,
                f"the height error at the verification points reached "
                f"{verification.max_abs_height_error_mm:.3f} mm (limit "
                f"{self.cell.checks.max_verification_height_mm} mm): the correction was "
                f"rolled back to version {before.version}'s values as version {back.version}")
        # verified on the block: saved on the controller, so that it survives a restart
        return await _persist(self.dev.controller, before), verification

    async def verify(self, result: CalibrationResult, applied: bool,
                     held_deg: Array | None = None) -> Verification:
        self.phase = Phase.VERIFY
        self.progress("verifying at 20 points 30 mm above the top face", 0.5)
        # The poses as a cell that sends joints computes them: the calibrated model's
        # inverse kinematics (the D-H deltas an extended fit estimated), the points above
        # the block as it was estimated (its faces and levelling).
        arm = calibrated_robot(self.robot, result)
        est = estimated_block(self.block, result)
        plan = await self.offload(verification_plan, arm, self.mount, est,
                                  np.array(self.cell.verification_reference_deg))
        n = len(plan.targets_mm)
        # the joints commanded less their estimated sag under gravity (where the fit
        # estimated compliance): the controller's correction holds the offsets only; and
        # less what the correction written (`held_deg`, the deployable offsets) leaves of
        # the identified ones: the calibrated model's joints, compensated
        sag = joint_sag_deg(self.robot, result, plan.joints_deg)
        shift = sag if held_deg is None else sag + (np.asarray(result.offsets_deg) - held_deg)
        limit = self.cell.checks.max_verification_height_mm
        if not applied:
            # Predicted: 2 sigma of the tool point's height above the top face, from the
            # fit's whole covariance, at the readings the poses will have once the
            # correction is written (true = reading + offset).
            sig = await self.offload(
                predicted_height_sigma_mm, self.robot, self.mount, self.block,
                self.observations(), self.weights, result,
                plan.joints_deg - sag - result.offsets_deg, top_face(self.block))
            h = 2.0 * sig
            m = float(np.max(h))
            return Verification(False, n, h, np.ones(n), m, m <= limit)
        assert self.search is not None
        k = top_face(est)
        nk, ck = est.face_normals[k], float(est.face_offsets_mm[k])
        values = {p.name: p.value for p in result.parameters}
        scale = values.get("sound_speed_scale", 1.0)
        ref = self.search.reference_amplitude_pct or self.cell.pulser.expected_echo_pct
        # filled point by point (NaN: not measured yet), so that a verification that
        # stops half-way (no echo, cancelled, a device lost) still shows what it measured
        ver = Verification(True, n, np.full(n, np.nan), np.full(n, np.nan), math.nan, False,
                           np.full(n, np.nan))
        self.verification = ver

        async def measure(joints_deg: Array, targets_mm: Array, what: str,
                          share: tuple[float, float], heights: Array,
                          ratios: Array | None) -> None:
            assert self.search is not None
            for i, (q, target) in enumerate(zip(joints_deg, targets_mm, strict=True)):
                self.progress(f"verification point {i + 1} of {n}{what}",
                              share[0] + share[1] * i / n)
                expected = (float(nk @ target) - ck) / scale
                await self.search.set_gate(expected - 10.0, expected + 10.0)
                await self.search.move(q, travel=True)
                shot = await self.search.shoot(self.opt.verification_pulses)
                if not shot.has_echo:
                    raise CalibrationFailedError(
                        Phase.VERIFY, f"verification point {i + 1}{what}: no echo from the "
                        "top face with the correction applied")
                heights[i] = shot.water_path_mm(self.search.temperature_c) - expected
                if ratios is not None:
                    ratios[i] = shot.amplitude_pct / ref

        await measure(plan.joints_deg - shift, plan.targets_mm, "", (0.5, 0.25),
                      ver.height_error_mm, ver.amplitude_ratio)
        # The same points as the cell's own programs command them: the controller's
        # nominal inverse kinematics, the correction it holds doing the rest.
        nominal = await self.offload(verification_plan, self.robot, self.mount, est,
                                     np.array(self.cell.verification_reference_deg))
        assert ver.nominal_height_error_mm is not None
        await measure(nominal.joints_deg, nominal.targets_mm,
                      " (the controller's own kinematics)", (0.75, 0.25),
                      ver.nominal_height_error_mm, None)
        ver.max_abs_height_error_mm = float(np.max(np.abs(ver.height_error_mm)))
        ver.passed = ver.max_abs_height_error_mm <= limit
        return ver


async def run_calibration(
    robot: RobotModel,
    cell: CellConfig,
    devices: CellDevices,
    options: RunOptions | None = None,
    *,
    sink: Sink | None = None,
    progress: ProgressSink | None = None,
    offload: Offload = in_thread,
) -> CalibrationRun:
    """A whole calibration through the devices. Raises CalibrationFailedError (with the phase
    and the reason) on any failure, after stopping the arm; re-raises cancellation after
    stopping the arm. No correction is written unless validation passed. Without
    `options`, those the cell config asks for (RunOptions.for_cell). Every CPU-heavy
    call runs through `offload` (uscald.offload: a worker thread by default, the
    daemon's worker process in the daemon)."""
    opt = options or RunOptions.for_cell(cell)
    run = _Run(robot, cell, devices, opt, sink, progress, offload)
    written: Correction | None = None
    verification: Verification | None = None
    sent_before = _sent_again(devices)
    async with _left_safe(run):
        temp, before = await run.preflight()
        run.correction_before = before
        taught = await run.teach()
        await run.round(Phase.COARSE, replace(opt.coarse, seed=opt.seed), taught, (),
                        (await run.zero()).offsets_deg)
        coarse_obs = tuple(p.observation() for p in run.peaks[len(taught):])
        try:
            coarse = (await offload(identify, robot, run.mount, run.block,
                                    [*taught, *coarse_obs], opt.steering)).offsets_deg
        except IdentificationError:
            coarse = (await run.zero()).offsets_deg
        await run.round(Phase.FINE, replace(opt.fine, seed=opt.seed + 1), taught, coarse_obs,
                        coarse)
        result = await run.solve()
        first_order = await offload(
            taylor_step_offsets, robot, run.mount, run.block, run.observations(), run.weights)
        assert run.scan_deg is not None
        # the configured tool's beam driven right: joint 6's offset with the squint
        # (the combination the observations determine), not its mechanical zero alone
        for_beam = result.for_beam()
        deployment = await offload(functools.partial(
            deployable_offsets, robot, for_beam, run.mount, run.scan_deg,
            orientation_lever_mm=cell.scan_volume_of().orientation_lever_mm))
        # what the correction takes (the cell config's `correction`)
        to_write = (deployment.offsets_deg if cell.correction == "deployable"
                    else np.asarray(for_beam.offsets_deg, dtype=float))
        checks = run.validate(result, before, to_write)
        if opt.dry_run:
            verification = await run.verify(for_beam, applied=False, held_deg=to_write)
        else:
            written, verification = await run.apply_verified(for_beam, to_write, before)
        run.phase = Phase.VERIFY
        run.progress("done", 1.0)
    assert run.search is not None
    if run.missed:
        run.notes.append(f"{run.missed} planned poses found no echo and were skipped")
    sent = {k: n - sent_before.get(k, 0) for k, n in _sent_again(devices).items()}
    if any(sent.values()):
        run.notes.append("requests sent again after a late answer (uscald.devices.retry): "
                         + ", ".join(f"{k} {n}" for k, n in sorted(sent.items()) if n))
    return CalibrationRun(result, run.peaks, checks, run.search.budget, before, written,
                          verification, temp, run.weights, run.missed, run.notes, first_order,
                          deployment, to_write)


class _ApplyRun(_Run):
    """The run machinery for a stored run's apply: its observations are the stored ones
    (solved again, never measured), its progress the apply's own, 0..1."""

    def __init__(self, robot: RobotModel, cell: CellConfig, devices: CellDevices,
                 options: RunOptions, observations: list[Observation],
                 progress: ProgressSink | None, offload: Offload) -> None:
        super().__init__(robot, cell, devices, options, None, progress, offload)
        self.stored = list(observations)
        self.profile_first = False

    def observations(self) -> list[Observation]:
        return list(self.stored)

    def progress(self, message: str, fraction_of_phase: float = 0.0) -> None:
        f = {Phase.PREFLIGHT: 0.0, Phase.SOLVE: 0.1}.get(self.phase, fraction_of_phase)
        self.say(ProgressEvent(self.phase, min(f, 1.0), message))


class CorrectionApply:
    """A stored run's correction written and verified through the devices: the daemon's
    apply, the run's own last phases (`_Run.apply_verified`: write, read back, the 20
    points measured twice, saved on the controller once passed, rolled back otherwise)
    after the pre-flight's device checks and the run's result solved again from its
    stored observations (the same identification of the same observations: the same
    result, which `identified_offsets_deg`, the run's record, must match).

    Calling it raises CalibrationFailedError (with the phase and the reason) on any
    failure and re-raises cancellation, in either case after stopping the arm and putting
    back the correction found where one was written (as a run does). What it got to is
    kept: `written` (the version written, before any rollback), `verification` (what it
    measured, NaN where it did not get to) and `water_temperature_c`."""

    def __init__(self, robot: RobotModel, cell: CellConfig, devices: CellDevices,
                 options: RunOptions, observations: list[Observation],
                 correction_offsets_deg: Array, identified_offsets_deg: Array, *,
                 reference_amplitude_pct: float | None = None,
                 progress: ProgressSink | None = None, offload: Offload = in_thread) -> None:
        self._run = _ApplyRun(robot, cell, devices, options, observations, progress, offload)
        self.offsets_deg = np.asarray(correction_offsets_deg, dtype=float)
        self.identified_deg = np.asarray(identified_offsets_deg, dtype=float)
        self.reference_amplitude_pct = reference_amplitude_pct
        self.water_temperature_c: float | None = None

    @property
    def phase(self) -> Phase:
        return self._run.phase

    @property
    def written(self) -> Correction | None:
        return self._run.written

    @property
    def verification(self) -> Verification | None:
        return self._run.verification

    async def __call__(self, measured_on: Correction) -> tuple[Correction, Verification]:
        """Apply on top of `measured_on` (the correction the run measured on, which the
        controller must still hold); returns the correction saved and its verification."""
        run = self._run
        ctl = run.dev.controller
        async with _left_safe(run):
            self.water_temperature_c = await run.devices_ready()
            now = await ctl.read_correction()
            if (now.version, now.values_deg) != (measured_on.version, measured_on.values_deg):
                raise CalibrationFailedError(
                    Phase.PREFLIGHT, f"the controller holds correction version {now.version} "
                    f"{list(now.values_deg)}, the run measured on top of version "
                    f"{measured_on.version} {list(measured_on.values_deg)}: run again")
            run.correction_before = now
            await run.start_search(self.water_temperature_c)
            assert run.search is not None
            # the run's normal-incidence echo: what the verification's amplitudes are
            # judged against
            run.search.reference_amplitude_pct = self.reference_amplitude_pct
            result = await run.solve()
            gap = float(np.max(np.abs(np.asarray(result.offsets_deg) - self.identified_deg)))
            if not gap <= 1e-9:
                raise CalibrationFailedError(
                    Phase.SOLVE, f"the run's observations solved again give offsets "
                    f"{gap:.3g} deg from the ones it recorded (another uscald since?): run "
                    "again")
            # (verified with joint 6 for the beam, as the run verified: section 13)
            saved, verification = await run.apply_verified(result.for_beam(), self.offsets_deg,
                                                           now)
            run.progress("done", 1.0)
            return saved, verification


@contextlib.asynccontextmanager
async def _left_safe(run: _Run) -> AsyncIterator[None]:
    """Around a run's motion (a calibration, the daemon's apply): any failure, and
    cancellation, stop the arm and leave it settled; one after the correction may have
    been written puts back the one found (no correction no verification passed is left on
    the controller). A device's failure is raised as CalibrationFailedError at the phase
    it happened in; cancellation and internal errors are re-raised as they are."""
    ctl = run.dev.controller
    try:
        yield
    except asyncio.CancelledError:
        await _leave_stopped(ctl)
        if run.phase in (Phase.APPLY, Phase.VERIFY):
            await _restore(ctl, run)
        raise
    except CalibrationFailedError as exc:
        await _leave_stopped(ctl)
        restored = await _restore_unverified(ctl, run)
        if restored:  # (a failed verification's rollback has already put it back)
            raise CalibrationFailedError(exc.phase, f"{exc.reason}; {restored}") from None
        raise
    except (DeviceError, NoEchoError, JointLimitError) as exc:
        await _leave_stopped(ctl)
        why = f"{exc}"
        restored = await _restore_unverified(ctl, run)
        if restored:
            why += f"; {restored}"
        raise CalibrationFailedError(run.phase, why) from None
    except Exception:
        # an internal error: the arm stopped and the correction put back all the same
        await _leave_stopped(ctl)
        await _restore_unverified(ctl, run)
        raise


def _status_problems(st: RobotStatus) -> list[str]:
    """What in the controller's STATUS stops a run (the preflight's checks)."""
    problems = []
    if st.drives_powered != 1:
        problems.append("the arm's drives are not powered")
    if st.e_stopped == 1:
        problems.append("an emergency stop is active")
    if st.in_error == 1:
        problems.append(f"the controller reports error {st.error_code}")
    if st.mode != 2:
        problems.append("the controller is not in remote (auto) mode")
    if st.motion_possible != 1 and not problems:
        problems.append("the controller says no motion is possible")
    return problems


def _sent_again(devices: CellDevices) -> dict[str, int]:
    """The device clients' retries so far, per device and request."""
    out: dict[str, int] = {}
    for name, client in (("controller", devices.controller), ("digitizer", devices.digitizer)):
        counters = getattr(client, "retries", None)  # (a test's stand-in has none)
        if counters is not None:
            out.update({f"{name} {k}": int(n) for k, n in counters.retries.items()})
    return out


async def _persist(controller: StaubliController, before: Correction) -> Correction:
    try:
        return await controller.persist_correction()
    except DeviceError as exc:
        back = await controller.rollback_correction(to_version=before.version)
        raise CalibrationFailedError(
            Phase.APPLY, f"the correction could not be saved on the controller ({exc}): "
            f"version {before.version}'s values restored as version {back.version}") from None


async def _restore_unverified(controller: StaubliController, run: _Run) -> str | None:
    """A run that failed once its correction may be on the controller (a write whose
    read-back failed, a link lost, no echo at a verification point): a correction no
    verification passed is not left there, the one found put back."""
    if run.phase not in (Phase.APPLY, Phase.VERIFY):
        return None
    return await _restore(controller, run)


async def _restore(controller: StaubliController, run: _Run) -> str | None:
    """A run stopped (cancelled, or failed) once its correction may be on the
    controller: put the one it found back (as a new version, so that the history shows
    both). Says what it did, None where there was nothing to undo."""
    before = run.correction_before
    if before is None:
        return None
    try:
        now = await controller.read_correction()
        if now.values_deg == before.values_deg:
            return None
        back = await controller.rollback_correction(to_version=before.version)
    except (DeviceError, OSError) as exc:
        msg = (f"the controller's correction could not be put back to version "
               f"{before.version} ({exc}): check it (uscald correction) before the next scan")
        log.error("%s", msg)
        return msg
    msg = f"version {before.version}'s values restored as version {back.version}"
    log.warning("stopped after the correction was written: %s", msg)
    return msg


async def _leave_stopped(controller: StaubliController) -> None:
    """Stop the arm and wait until it is settled; if the link is gone, the controller
    stops the arm itself when its client goes (drivers/staubli_val3/PROTOCOL.md)."""
    with contextlib.suppress(DeviceError, OSError):
        await controller.stop()
        for _ in range(50):
            st = await controller.get_status()
            if st.in_motion != 1:
                return
            await asyncio.sleep(0.02)


@dataclass(frozen=True)
class DeviceEndpoints:
    """Where the cell's three devices are: the controller's TCP ports, the pulser's
    pyserial URL, the digitizer's python-can interface and channel (and its extra bus
    arguments, such as udp_multicast's port) and its node (DIGITIZER.md)."""

    host: str
    motion_port: int
    state_port: int
    pulser_url: str
    can_interface: str
    can_channel: str
    can_options: tuple[tuple[str, int | str], ...] = ()
    can_node: int = 1

    @classmethod
    def of(cls, d: dict[str, Any]) -> DeviceEndpoints:
        """From the JSON line `uscald sim` prints (controller, pulser, digitizer)."""
        c, p, g = d["controller"], d["pulser"], d["digitizer"]
        opts = (("port", int(g["port"])),) if "port" in g else ()
        return cls(c["host"], int(c["motion_port"]), int(c["state_port"]), p["url"],
                   g["interface"], g["channel"], opts, int(g.get("node", 1)))


async def open_devices(robot: RobotModel, ends: DeviceEndpoints) -> CellDevices:
    """Connect the three clients; on any failure, close what was opened and raise
    CalibrationFailedError naming the device."""
    import can

    from uscald.devices.controller import ControllerSettings
    from uscald.devices.digitizer import DigitizerError, DigitizerSettings
    from uscald.devices.pulser import PulserSettings

    ctl = StaubliController(robot, ControllerSettings(
        host=ends.host, motion_port=ends.motion_port, state_port=ends.state_port))
    pul = PulserReceiver(PulserSettings(ends.pulser_url))
    dset = DigitizerSettings(interface=ends.can_interface, channel=ends.can_channel,
                             node=ends.can_node)
    opened: list[Callable[[], object]] = []
    try:
        await ctl.connect()
        opened.append(ctl.close)
        await pul.open()
        opened.append(pul.close)
        bus = None
        if ends.can_options:
            try:
                extra: dict[str, Any] = dict(ends.can_options)
                bus = can.Bus(interface=ends.can_interface, channel=ends.can_channel, **extra)
            except (can.CanError, OSError, ValueError) as exc:
                raise DigitizerError(f"digitizer on {ends.can_interface}:{ends.can_channel}:"
                                     f" cannot open the bus: {exc}") from None
        dig = Digitizer(dset, bus=bus)
        await dig.start()
        if bus is not None:
            opened.append(bus.shutdown)
        opened.append(dig.close)
    except DeviceError as exc:
        for close in reversed(opened):
            with contextlib.suppress(Exception):
                r = close()
                if asyncio.iscoroutine(r):
                    await r
        raise CalibrationFailedError(Phase.PREFLIGHT, f"{exc}") from None
    return CellDevices(ctl, pul, dig)


async def close_devices(devices: CellDevices) -> None:
    await devices.digitizer.close()
    if devices.digitizer.bus is not None:
        devices.digitizer.bus.shutdown()
    await devices.pulser.close()
    await devices.controller.close()
