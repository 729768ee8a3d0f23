"""The echo-peak posture search: normal incidence on a face, through the devices.

Given a face and a predicted pose (identification.sequential), the search finds the
encoder reading at which the real beam is normal to the face, using nothing but what
the devices report: the settled joint reading (controller), the echo's amplitude and
time of flight per pulse (digitizer), at the gain the pulser-receiver holds. The
algorithm and its budget are in docs/search.md; in short:

1. **Travel** to the prediction and fire. An echo above the gate's threshold means the
   beam is within the main lobe (about 0.7 deg of normal for the 5 MHz, 12.7 mm probe):
   go to 3.
2. **Acquire** (no echo): step and shoot over hexagonal rings around the prediction,
   out to the cone the cell's worst zero error needs, at a spacing finer than the
   detectable beam (`acquire_spacing_deg`), with the gain raised by
   `acquire_gain_boost_db` so that the detectable part of the main lobe is wider. The
   first ring point with an echo ends it; none in the whole cone is a NoEchoError.
3. **Climb** (after an acquisition, or when the echo is weak): at the reference gain,
   move to the best of six neighbours `climb_step_deg` away until none is better.
   From the first side lobe (about 1.1 deg off normal) the neighbour towards the centre
   lands in the main lobe, so the climb leaves the side lobe for the main lobe.
4. **Refine**: a three-point fit of the log-amplitude along each tilt axis at
   +-`refine_half_span_deg` around the centre gives the peak,
   x0 = s (ln A+ - ln A-) / (2 (2 ln A0 - ln A+ - ln A-)), exact for a Gaussian lobe and
   unbiased for any symmetric lobe once centred; recentre and repeat until the step is
   below `refine_tolerance_deg`. No beam model is assumed beyond a symmetric peak.
5. **Read** at the peak: the settled joint reading, a burst for the amplitude and the
   time of flight (the gate's mean or, where asked, the A-scan cross-correlated against
   the reference echo: uscald.tof). A peak weaker than `side_lobe_ratio` x the first
   normal-incidence amplitude of the run is a side lobe, never an observation.

Tilts are rotations of the whole tool about the transducer's face centre, about two
axes normal to the predicted beam; their joint targets come from the daemon's model
(the nominal arm with the provisional zero) by inverse kinematics from the prediction,
and go to the controller as absolute MOVE_JOINTS targets: every point of a search is
defined from one centre, so nothing drifts from step to step.
"""

from __future__ import annotations

import itertools
import logging
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field, replace

import numpy as np

from uscald.acoustics import sound_speed_water_m_s, water_path_mm
from uscald.beam import ProbeSpec, tilt_width_6db_deg
from uscald.compliance import approach_direction
from uscald.devices.controller import StaubliController
from uscald.devices.digitizer import Digitizer
from uscald.devices.pulser import PulserReceiver
from uscald.errors import NoEchoError
from uscald.geometry import CalibrationBlock, TransducerMount
from uscald.identification.observations import Observation
from uscald.identification.sequential import Prediction
from uscald.kinematics import Array, RobotModel, rotvec_to_matrix, unit
from uscald.motion_time import SETTLE_S, move_duration_s
from uscald.offload import Offload, in_thread
from uscald.protocols.digitizer_can import SAMPLE_RATE_HZ, GateConfig, GateStatus
from uscald.tof import ReferenceEcho, TimeOfFlight, tof_from_ascan

log = logging.getLogger("uscald.search")

TOF_METHODS = ("gate", "ascan")
Tilt = tuple[float, float]
# Largest joint turn (deg) per degree of tilt: 1 / 0.25, the planner's distance from the
# wrist singularity (planning.SINGULAR_COS_J5).
MAX_TURN_PER_TILT = 4.0


# The -6 dB full tilt width (deg) the lattice, steps and side-lobe ring below are set
# for: the demo probe's (5 MHz, 12.7 mm) plane-wave limit; SearchSettings.for_beam scales
# them to another probe's width at the predicted water path (uscald.beam).
REFERENCE_BEAM_WIDTH_DEG = 0.94
# The beam profile across a peak: shots over +-PROFILE_SPAN expected widths.
PROFILE_POINTS = 13
PROFILE_SPAN = 1.2
# A measured width this far from the probe's expected one is worth a warning.
BEAM_WIDTH_WARNING = 0.25
# Targets this close (deg, every joint) are one (reuse_approach): the inverse kinematics'
# own precision, far below the encoders' resolution.
REUSE_TOLERANCE_DEG = 1e-6


@dataclass(frozen=True)
class SearchSettings:
    speed_pct: float = 25.0
    cone_half_angle_deg: float = 12.0
    acquire_spacing_deg: float = 0.9  # finer than the -6 dB width (0.94 deg)
    acquire_gain_boost_db: float = 8.0
    acquire_pulses: int = 2
    climb_step_deg: float = 0.8
    escape_radius_deg: float = 1.1  # from a side lobe's ring to the main lobe
    climb_max_steps: int = 12
    refine_half_span_deg: float = 0.35
    refine_pulses: int = 4
    refine_tolerance_deg: float = 0.004
    refine_max_iterations: int = 12
    final_pulses: int = 16
    # Every shot of the climb, the refinement and the peak's reading approached from
    # one side (metrology's unidirectional approach): each joint first to its target
    # less this much, then to the target, so that each gear sits on the same flank of
    # its lost motion at every reading; 0: straight to each target.
    approach_deg: float = 0.05
    # True: the travel to a predicted pose approaches it from one side too, and a shot
    # at a target the arm already stands at (approached there, not moved since) fires
    # without moving again: the gears on the same flanks as a second approach would
    # leave them, two moves fewer per search. The check's (uscald.check); the
    # calibration's searches keep False until their figures are measured again.
    reuse_approach: bool = False
    side_lobe_ratio: float = 0.3
    expected_echo_pct: float = 60.0  # at normal incidence, until the run measures it
    gate_margin_mm: float = 25.0
    threshold_pct: float = 10.0
    tof_method: str = "gate"

    def for_beam(self, width_deg: float) -> SearchSettings:
        """These settings for a beam `width_deg` wide (the -6 dB full tilt width of the
        echo): the acquisition lattice, the climb's step, the side-lobe ring and the
        refinement's span scale with it (a lattice finer than the detectable beam, a
        refinement within its -3 dB points, the first side lobe at 1.16 widths for a
        piston); the cone, the tolerances and the pulses do not."""
        k = width_deg / REFERENCE_BEAM_WIDTH_DEG
        if not (math.isfinite(k) and k > 0):
            raise ValueError(f"beam width {width_deg!r} deg: must be positive")
        return replace(self, acquire_spacing_deg=self.acquire_spacing_deg * k,
                       climb_step_deg=self.climb_step_deg * k,
                       escape_radius_deg=self.escape_radius_deg * k,
                       refine_half_span_deg=self.refine_half_span_deg * k)

    def __post_init__(self) -> None:
        if self.tof_method not in TOF_METHODS:
            raise ValueError(f"tof_method {self.tof_method!r}: expected one of "
                             f"{', '.join(TOF_METHODS)}")
        for name in ("cone_half_angle_deg", "acquire_spacing_deg", "climb_step_deg",
                     "refine_half_span_deg", "refine_tolerance_deg", "speed_pct"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"search {name} {v}: must be positive")
        if not (math.isfinite(self.approach_deg) and 0 <= self.approach_deg <= 1):
            raise ValueError(f"search approach_deg {self.approach_deg}: must be within 0..1")


@dataclass
class Budget:
    """What the searches cost: exact counts, and the robot time the motion model gives."""

    moves: int = 0
    pulses: int = 0
    travel_s: float = 0.0  # moves to a predicted pose
    search_s: float = 0.0  # moves of the search itself
    settle_s: float = 0.0
    pulse_s: float = 0.0

    @property
    def robot_time_s(self) -> float:
        return self.travel_s + self.search_s + self.settle_s + self.pulse_s

    def as_dict(self) -> dict[str, float | int]:
        return {"moves": self.moves, "pulses": self.pulses, "travel_s": self.travel_s,
                "search_s": self.search_s, "settle_s": self.settle_s,
                "pulse_s": self.pulse_s, "robot_time_s": self.robot_time_s}


@dataclass(frozen=True)
class Shot:
    """The bursts fired at one pose: mean amplitude and its scatter, echoes, times."""

    amplitude_pct: float
    log_sigma: float  # standard deviation of ln(amplitude) of one pulse
    echoes: int
    pulses: int
    tof_ns: Array

    @property
    def has_echo(self) -> bool:
        return self.echoes > 0

    def water_path_mm(self, temperature_c: float) -> float:
        """The mean time of flight of the echoes as a water path at `temperature_c`."""
        return float(water_path_mm(float(np.mean(self.tof_ns)) * 1e-9, temperature_c))


@dataclass(frozen=True)
class EchoPeak:
    """Normal incidence on a face, as found by the search."""

    face: int
    joints_deg: Array  # settled reading at the peak
    water_path_mm: float
    water_path_sigma_mm: float
    time_of_flight: TimeOfFlight
    amplitude_pct: float
    precision_deg: float  # the search's own 1-sigma estimate, per tilt axis
    moves: int
    pulses: int
    acquired: bool  # an acquisition over the cone was needed
    offset_from_prediction_deg: float
    amplitude_map: tuple[tuple[float, float, float], ...] = field(default=())
    beam_width_deg: float | None = None  # measured across the peak (find_peak's profile)

    def observation(self) -> Observation:
        return Observation(self.joints_deg, self.face, self.water_path_mm)


def hex_rings(spacing: float, radius: float) -> list[tuple[float, float]]:
    """Points of a hexagonal lattice within `radius`, ring by ring outwards, each ring
    walked around (so that consecutive points are one spacing apart)."""
    pts = [(0.0, 0.0)]
    dirs = [(math.cos(math.radians(60 * i)), math.sin(math.radians(60 * i))) for i in range(6)]
    k = 1
    while k * spacing * math.sqrt(3) / 2 <= radius:
        x, y = k * spacing * dirs[4][0], k * spacing * dirs[4][1]
        for side in range(6):
            dx, dy = dirs[side]
            for _ in range(k):
                if math.hypot(x, y) <= radius:
                    pts.append((x, y))
                x, y = x + dx * spacing, y + dy * spacing
        k += 1
    return pts


# The search's measuring closure: fire `n` pulses at a tilt (deg) from the prediction.
_At = Callable[[Tilt, int], Awaitable["Shot"]]


class EchoSearch:
    """Searches of one run: the device clients, the model, the reference echo."""

    def __init__(
        self,
        robot: RobotModel,
        mount: TransducerMount,
        block: CalibrationBlock,
        controller: StaubliController,
        pulser: PulserReceiver,
        digitizer: Digitizer,
        *,
        settings: SearchSettings,
        water_temperature_c: float,
        gain_db: float,
        prf_hz: float,
        probe: ProbeSpec | None = None,
        offload: Offload = in_thread,
    ) -> None:
        """`settings` are for the reference beam (REFERENCE_BEAM_WIDTH_DEG); with the
        cell's `probe`, each search scales them to its beam at the predicted water path
        (uscald.beam's estimate: the daemon's own, not the emulator's model). The
        inverse kinematics run through `offload` (uscald.offload)."""
        self.robot = robot
        self.mount = mount
        self.block = block
        self.controller = controller
        self.pulser = pulser
        self.digitizer = digitizer
        self.base_settings = settings
        self.settings = settings  # for the search in progress: for_beam(width_deg)
        self.width_deg = REFERENCE_BEAM_WIDTH_DEG
        self.probe = probe
        self.temperature_c = water_temperature_c
        self.gain_db = gain_db
        self.prf_hz = prf_hz
        self.offload = offload
        self.budget = Budget()
        self.reference_amplitude_pct: float | None = None
        self.reference_echo: ReferenceEcho | None = None
        self._gate: GateConfig | None = None
        self._gain_now = gain_db
        self._here: Array | None = None
        # the target of the last approach, while the arm stands there (reuse_approach)
        self._approached: Array | None = None

    @property
    def gate(self) -> GateConfig | None:
        """The gate in force, as the digitizer acknowledged it (None before the first)."""
        return self._gate

    def beam_width_deg(self, water_path_mm: float) -> float:
        """The echo's -6 dB full tilt width expected at a water path (the reference
        width without a probe)."""
        if self.probe is None:
            return REFERENCE_BEAM_WIDTH_DEG
        c = float(sound_speed_water_m_s(self.temperature_c))
        return tilt_width_6db_deg(self.probe, max(water_path_mm, 1.0), c)

    def settings_at(self, water_path_mm: float) -> SearchSettings:
        """The search's settings for the beam at a water path."""
        if self.probe is None:
            return self.base_settings
        return self.base_settings.for_beam(self.beam_width_deg(water_path_mm))

    # ----------------------------------------------------------- devices
    async def _set_gain(self, gain_db: float) -> None:
        if gain_db != self._gain_now:
            await self.pulser.set("GN", f"{gain_db:.1f}")
            self._gain_now = gain_db

    async def set_gate(self, lo_mm: float, hi_mm: float) -> None:
        """Gate the water paths lo..hi (mm) at the run's sound speed."""
        c = float(sound_speed_water_m_s(self.temperature_c)) * 1e3  # mm/s
        lo = max(self.mount.water_path_min_mm - 5.0, lo_mm)
        hi = min(self.mount.water_path_max_mm + 5.0, hi_mm)
        start = 10.0 * math.floor(2e9 * lo / c / 10.0)
        width = 10.0 * math.ceil(2e9 * (hi - lo) / c / 10.0)
        cfg = GateConfig(start, max(width, 100.0), self.settings.threshold_pct, 1)
        if cfg != self._gate:
            self._gate = await self.digitizer.configure_gate(cfg)

    def approach_direction(self, q_deg: Array) -> Array:
        """The direction (+1 / -1 per joint) each joint's last motion takes
        (uscald.compliance.approach_direction: against gravity's torque, else upwards)."""
        return approach_direction(self.robot, np.radians(q_deg))

    async def approach(self, q_deg: Array, travel: bool = False) -> Array:
        """The move to `q_deg` from one side: through `approach_deg` short of it in every
        joint, on the side approach_direction says (left out where that lies outside a
        travel range); the settled reading. With `reuse_approach`, none where the arm
        already stands at `q_deg`, approached and not moved since (a target the inverse
        kinematics gave again, within REUSE_TOLERANCE_DEG). `travel`: the move to the
        point short of it is counted as travel."""
        q = np.asarray(q_deg, dtype=float)
        if (self.settings.reuse_approach and self._approached is not None
                and self._here is not None
                and float(np.max(np.abs(q - self._approached))) <= REUSE_TOLERANCE_DEG):
            return self._here
        a = self.settings.approach_deg
        pre = q - a * self.approach_direction(q)
        if a > 0 and bool(self.robot.within_limits(pre)):
            await self.move(pre, travel=travel)
        reading = await self.move(q_deg)
        self._approached = q.copy()
        return reading

    async def travel_to(self, q_deg: Array) -> Array:
        """The travel to a predicted pose: a move, or with `reuse_approach` an approach
        (the shot there then serves the search's first point too)."""
        if self.settings.reuse_approach:
            return await self.approach(q_deg, travel=True)
        return await self.move(q_deg, travel=True)

    async def move(self, q_deg: Array, travel: bool = False) -> Array:
        """One joint move, counted; returns the settled reading."""
        self._approached = None
        here = self._here if self._here is not None else self.controller.joints_deg
        if here is not None:
            t = move_duration_s(np.asarray(q_deg) - here, np.array(self.robot.speed_max_deg_s),
                                self.settings.speed_pct)
            if travel:
                self.budget.travel_s += t
            else:
                self.budget.search_s += t
        self.budget.settle_s += SETTLE_S
        self.budget.moves += 1
        reading = await self.controller.move_joints(q_deg, self.settings.speed_pct)
        self._here = reading
        return reading

    async def shoot(self, n: int) -> Shot:
        burst = await self.digitizer.acquire(n)
        self.budget.pulses += n
        self.budget.pulse_s += n / self.prf_hz
        res = burst.results
        if not res:
            raise NoEchoError(f"{self.digitizer.where}: none of {n} gate results arrived")
        amp = np.array([max(r.amplitude_pct, 0.025) for r in res])
        echo = [r for r in res if r.status in (GateStatus.ECHO, GateStatus.SATURATED)]
        la = np.log(amp)
        return Shot(float(np.exp(la.mean())), float(la.std(ddof=1)) if len(la) > 1 else 0.05,
                    len(echo), len(res), np.array([r.time_of_flight_ns for r in echo]))

    # ----------------------------------------------------------- geometry
    def standoffs(self, centre: Prediction) -> list[float]:
        """Standoffs (mm, along the beam) whose water-path windows cover where the face
        may be: +-2.2 sigma of the prediction, the farthest first, so that the transducer
        never starts closer to the face than the prediction allows."""
        m = self.mount
        w_lo, w_hi = m.water_path_min_mm + 5.0, m.water_path_max_mm - 5.0
        k = 2.2 * centre.water_path_sigma_mm
        lo, hi = centre.water_path_mm - k, centre.water_path_mm + k
        if w_lo <= lo and hi <= w_hi:
            return [0.0]
        out = [w_lo - lo]  # the nearest plausible face at the window's near end
        covered = lo + (w_hi - w_lo)
        while covered < hi and len(out) < 4:
            out.append(out[-1] - (w_hi - w_lo) + 10.0)
            covered += w_hi - w_lo - 10.0
        return out

    async def _targets(self, centre: Prediction, zero_deg: Array,
                       tilts_deg: Array) -> tuple[Array, np.ndarray]:
        """`tilt_targets` off the event loop: an unreachable target costs the inverse
        kinematics its whole iteration budget (tens of ms), which would stall the device
        links and a service's requests."""
        return await self.offload(tilt_targets, self.robot, self.block, centre, zero_deg,
                                  tilts_deg, None)

    async def _reachable(self, centre: Prediction, zero_deg: Array, tilt: Tilt) -> bool:
        return bool((await self._targets(centre, zero_deg, np.array([tilt])))[1][0])

    # ----------------------------------------------------------- the search
    def prediction_at(self, q_deg: Array, zero_deg: Array, like: Prediction) -> Prediction:
        """The model's beam and face centre at reading `q_deg` (the uncertainty of `like`)."""
        F = self.robot.flange(np.radians(np.asarray(q_deg, dtype=float) + zero_deg))
        u = F[:3, :3] @ self.mount.beam
        return replace(like, joints_deg=np.asarray(q_deg, dtype=float), beam=u,
                       face_point_mm=F[:3, 3] + F[:3, :3] @ self.mount.face_mm)

    async def find_peak(self, face: int, centre: Prediction, zero_deg: Array, *,
                        first_look: Array | None = None,
                        profile: bool = False) -> EchoPeak:
        """Normal incidence on `face` near the predicted pose `centre`. `first_look`: a
        reading to try before the prediction (a taught pose: where an echo was found).
        `profile`: after the peak's reading, a scan across it along the first tilt axis
        measures the beam's -6 dB width (EchoPeak.beam_width_deg)."""
        self.width_deg = self.beam_width_deg(centre.water_path_mm)
        s = self.settings = self.settings_at(centre.water_path_mm)
        moves0, pulses0 = self.budget.moves, self.budget.pulses
        self._approached = None  # reused within one search only (not across a retry)
        name = self.block.face_name(face)
        self.robot.check_limits(centre.joints_deg)
        await self._set_gain(self.gain_db)
        # The cone the prediction's uncertainty needs (3.5 sigma), at least two rings, at
        # most the configured one (the worst zero error the cell allows).
        cone = min(s.cone_half_angle_deg, max(3.5 * centre.direction_sigma_deg,
                                              2.0 * s.acquire_spacing_deg))
        found: tuple[Prediction, Tilt, float] | None = None
        acquired = False
        tried: list[str] = []
        if first_look is not None:
            self.robot.check_limits(first_look)
            await self.set_gate(self.mount.water_path_min_mm, self.mount.water_path_max_mm)
            await self.travel_to(first_look)
            shot = await self.shoot(s.refine_pulses)
            if shot.has_echo:
                L = shot.water_path_mm(self.temperature_c)
                found = (replace(self.prediction_at(first_look, zero_deg, centre),
                                 water_path_mm=L), (0.0, 0.0), L)
        if found is None:
            found = await self._locate(centre, zero_deg, cone, tried)
            acquired = found is not None and found[1] != (0.0, 0.0)
        if found is None and tried and all("out of reach" in t for t in tried):
            raise NoEchoError(
                f"face {name} is out of reach: no joint solution puts the transducer at the "
                f"water paths it needs ({', '.join(tried)}); check the block's position in "
                "the cell config and the taught poses")
        if found is None:
            raise NoEchoError(
                f"face {name}: no echo anywhere within {cone:.1f} deg of the predicted pose "
                f"(predicted water paths tried: {', '.join(tried)}): check that the block "
                "is in place and immersed, that the transducer is wet and connected, and "
                "the pulser's gain")
        centre, c, L_seen = found
        # From here the echo is known: gate it closely, whatever the prediction said.
        await self.set_gate(L_seen - s.gate_margin_mm, L_seen + s.gate_margin_mm)
        measured: dict[Tilt, Shot] = {}

        async def at(tilt: Tilt, n: int) -> Shot:
            key = _key(tilt)
            if key in measured and measured[key].pulses >= n:
                return measured[key]
            q, ok = await self._targets(centre, zero_deg, np.array([tilt]))
            if not ok[0]:
                raise NoEchoError(
                    f"face {name}: no reachable pose for a tilt of ({tilt[0]:.2f}, "
                    f"{tilt[1]:.2f}) deg from the predicted pose (outside the joint ranges, "
                    "or so near the wrist singularity that the wrist would swing)")
            await self.approach(q[0])
            shot = await self.shoot(n)
            measured[key] = shot
            return shot

        here = await at(c, s.refine_pulses)
        ref = self.reference_amplitude_pct
        expect = ref if ref is not None else s.expected_echo_pct
        if acquired or ref is None or here.amplitude_pct < 0.7 * ref:
            c = await self._climb(c, at)

        async def escape(c: Tilt) -> Tilt | None:
            """From a side lobe's ring: the main lobe is about one ring radius away, in an
            unknown direction. Look around once, then climb from the best (None: no
            point of the ring reachable)."""
            log.info("face %s: peak at %.1f %%FSH looks like a side lobe; looking around",
                     name, measured[_key(c)].amplitude_pct)
            ring = [(c[0] + s.escape_radius_deg * math.cos(math.radians(30 * i)),
                     c[1] + s.escape_radius_deg * math.sin(math.radians(30 * i)))
                    for i in range(12)]
            shots: dict[Tilt, Shot] = {}
            for t in ring:
                if await self._reachable(centre, zero_deg, t):
                    shots[t] = await at(t, s.refine_pulses)
            if not shots:
                return None
            best = max(shots, key=lambda t: shots[t].amplitude_pct)
            return await self._climb(best, at)

        def weak(shot: Shot) -> bool:
            return shot.amplitude_pct < s.side_lobe_ratio * expect

        # A climb that ends on a side lobe's ring escapes before it refines (a refinement
        # there wanders between the ring's flanks), and a refinement that ends on one too.
        for _ in range(2):
            if not weak(await at(c, s.refine_pulses)):
                break
            nxt = await escape(c)
            if nxt is None:
                break
            c = nxt
        c, sigma = await self._refine(c, at)
        for _ in range(2):
            if not weak(await at(c, s.refine_pulses)):
                break
            nxt = await escape(c)
            if nxt is None:
                break
            c, sigma = await self._refine(nxt, at)
        # Read at the peak.
        q, ok = await self._targets(centre, zero_deg, np.array([c]))
        if not ok[0]:
            raise NoEchoError(f"face {name}: the peak lies outside the joint range")
        reading = await self.approach(q[0])
        final = await self.shoot(s.final_pulses)
        best_seen = max(v.amplitude_pct for v in measured.values())
        if not final.has_echo or final.tof_ns.size == 0:
            raise NoEchoError(f"face {name}: the echo was lost at the peak")
        if ref is not None and final.amplitude_pct < s.side_lobe_ratio * ref:
            raise NoEchoError(
                f"face {name}: the strongest echo found ({final.amplitude_pct:.1f} %FSH) is "
                f"under {s.side_lobe_ratio:.0%} of the normal-incidence echo ({ref:.1f} %FSH): "
                "a side lobe or another face, not normal incidence")
        if final.amplitude_pct < 0.9 * best_seen:
            log.warning("face %s: peak amplitude %.1f %% below a searched point's %.1f %%",
                        name, final.amplitude_pct, best_seen)
        if ref is None:
            self.reference_amplitude_pct = final.amplitude_pct
        tof = await self._time_of_flight(final)
        L = float(water_path_mm(tof.value_s, self.temperature_c))
        c_mm_s = float(sound_speed_water_m_s(self.temperature_c)) * 1e3
        width = await self._profile(c, at, final.amplitude_pct) if profile else None
        amap = tuple((k[0], k[1], v.amplitude_pct) for k, v in measured.items())
        return EchoPeak(
            face=face, joints_deg=reading, water_path_mm=L,
            water_path_sigma_mm=0.5 * c_mm_s * tof.sigma_s,
            time_of_flight=tof, amplitude_pct=final.amplitude_pct, precision_deg=sigma,
            moves=self.budget.moves - moves0, pulses=self.budget.pulses - pulses0,
            acquired=acquired, offset_from_prediction_deg=float(math.hypot(*c)),
            amplitude_map=amap, beam_width_deg=width,
        )

    async def _profile(self, c: Tilt, at: _At, peak_pct: float) -> float | None:
        """The -6 dB full width (deg) of the amplitude across the peak along the first tilt
        axis: PROFILE_POINTS shots over +-PROFILE_SPAN widths of the expected beam, the
        crossings of half the peak interpolated in log amplitude; None where a side's
        amplitude never falls to half within the span."""
        w = self.width_deg
        xs = np.linspace(-PROFILE_SPAN * w, PROFILE_SPAN * w, PROFILE_POINTS)
        amps = []
        for x in xs:
            try:
                amps.append((await at((c[0] + float(x), c[1]), self.settings.refine_pulses))
                            .amplitude_pct)
            except NoEchoError:
                amps.append(0.0)
        a = np.log(np.maximum(np.array(amps), 1e-3) / max(peak_pct, 1e-3))
        half = math.log(0.5)
        mid = PROFILE_POINTS // 2
        edges = []
        for side in (range(mid, PROFILE_POINTS - 1), range(mid, 0, -1)):
            for i in side:
                j = i + 1 if side.step > 0 else i - 1
                if a[i] >= half > a[j]:
                    edges.append(xs[i] + (half - a[i]) / (a[j] - a[i]) * (xs[j] - xs[i]))
                    break
            else:
                return None
        return float(abs(edges[0] - edges[1]))

    async def _locate(self, centre: Prediction, zero_deg: Array, cone_deg: float,
                      tried: list[str]) -> tuple[Prediction, Tilt, float] | None:
        """Where along the beam and in which direction the echo is: a shot at each
        standoff's centre, then the cone in shells (inner third, middle, outer). Each
        point of the cone is looked at from the standoff whose water-path window covers
        where the face must be if normal incidence lies there (the direction and the
        distance errors come from one zero: `conditional_water_path`), from two when
        one window is not enough, so that a far face costs no second pass over the cone.
        The pose, tilt and water path of the first echo, or None (and `tried` says where
        it looked)."""
        s = self.settings
        # Any echo within the transducer's range counts here; the refinement gates the
        # one found closely.
        await self.set_gate(self.mount.water_path_min_mm, self.mount.water_path_max_mm)
        backs: list[float] = []
        for back in self.standoffs(centre):
            at_pose = await self.offload(standoff, self.robot, centre, zero_deg, back)
            if at_pose is None:
                tried.append(f"{centre.water_path_mm + back:.0f} mm (out of reach)")
                continue
            tried.append(f"{at_pose.water_path_mm:.0f} mm")
            await self.travel_to(at_pose.joints_deg)
            first = await self.shoot(s.refine_pulses)
            if first.has_echo:
                return at_pose, (0.0, 0.0), first.water_path_mm(self.temperature_c)
            backs.append(back)
        pts = hex_rings(s.acquire_spacing_deg, cone_deg)[1:]
        if not pts or not backs:
            return None
        P = np.array(pts)
        r = np.hypot(*P.T)
        edges = [0.0, cone_deg] if len(backs) == 1 else [0.0, cone_deg / 3,
                                                         2 * cone_deg / 3, cone_deg]
        # Hundreds of inverse kinematics: off the event loop, which keeps the device links
        # (heartbeat, state stream) and a service's requests going meanwhile.
        targets = await self.offload(cone_targets, self.robot, self.mount, self.block, centre,
                                     zero_deg, P, backs)
        await self._set_gain(min(self.gain_db + s.acquire_gain_boost_db, 60.0))
        try:
            for lo, hi in itertools.pairwise(edges):
                for idx, bk, q, ok in targets:
                    shell = np.flatnonzero((r[idx] > lo) & (r[idx] <= hi) & ok)
                    hit = await self._acquire(q, shell)
                    if hit is None:
                        continue
                    j, L = hit
                    pose = await self.offload(standoff, self.robot, centre, zero_deg,
                                              float(bk[j]))
                    if pose is not None:
                        return pose, pts[idx[j]], L
            return None
        finally:
            await self._set_gain(self.gain_db)

    async def _acquire(self, q: Array, points: np.ndarray) -> tuple[int, float] | None:
        """Step and shoot over the targets `q[points]` (at the raised gain); the first
        index with an echo and the water path it gave, or None."""
        s = self.settings
        for i in points:
            await self.move(q[i])
            shot = await self.shoot(s.acquire_pulses)
            if shot.has_echo:
                return int(i), shot.water_path_mm(self.temperature_c)
        return None

    async def _climb(self, c: tuple[float, float], at: _At) -> tuple[float, float]:
        s = self.settings
        h = s.climb_step_deg
        here = await at(c, s.refine_pulses)
        for _ in range(s.climb_max_steps):
            best, best_shot = c, here
            for i in range(6):
                a = math.radians(60 * i)
                nb = (c[0] + h * math.cos(a), c[1] + h * math.sin(a))
                try:
                    shot = await at(nb, s.refine_pulses)
                except NoEchoError:
                    continue
                if shot.amplitude_pct > best_shot.amplitude_pct:
                    best, best_shot = nb, shot
            if best == c:
                return c
            log.debug("climb: (%.2f, %.2f) %.2f -> (%.2f, %.2f) %.2f", *c, here.amplitude_pct,
                      *best, best_shot.amplitude_pct)
            c, here = best, best_shot
        return c

    async def _refine(self, c: tuple[float, float], at: _At) -> tuple[tuple[float, float], float]:
        """Three-point fits along both axes, recentred until the step is within its own
        noise. An axis that is not concave here (a null, a lobe's flank) steps towards
        its stronger side instead and keeps the search going. NoEchoError if it never
        settles."""
        s = self.settings
        h = s.refine_half_span_deg
        for _ in range(s.refine_max_iterations):
            A0 = await at(c, s.refine_pulses)
            step = [0.0, 0.0]
            sig = [h, h]
            fitted = [False, False]
            for ax in (0, 1):
                e = (1.0, 0.0) if ax == 0 else (0.0, 1.0)
                plus = await at((c[0] + h * e[0], c[1] + h * e[1]), s.refine_pulses)
                minus = await at((c[0] - h * e[0], c[1] - h * e[1]), s.refine_pulses)
                lp, lm, l0 = (math.log(plus.amplitude_pct), math.log(minus.amplitude_pct),
                              math.log(A0.amplitude_pct))
                den = 2.0 * l0 - lp - lm
                if den <= 0.02:  # not a peak here: climb towards the stronger side
                    step[ax] = h if lp > lm else -h
                    continue
                fitted[ax] = True
                step[ax] = float(np.clip(h * (lp - lm) / (2.0 * den), -1.5 * h, 1.5 * h))
                # Noise of ln A per point, pulses averaged: propagated to x0.
                sl = math.sqrt((plus.log_sigma**2 + minus.log_sigma**2) / s.refine_pulses)
                sig[ax] = h * sl / (2.0 * den)
            c = (c[0] + step[0], c[1] + step[1])
            sigma = float(np.sqrt(0.5 * (sig[0] ** 2 + sig[1] ** 2)))
            log.debug("refine: A0 %.2f step (%.4f, %.4f) sigma %.4f", A0.amplitude_pct,
                      step[0], step[1], sigma)
            # Done when both axes were fitted and the step is within the tolerance or
            # within the noise of its own estimate (another iteration would move by noise).
            if all(fitted) and math.hypot(*step) < max(s.refine_tolerance_deg, 2.5 * sigma):
                return c, sigma
        raise NoEchoError(f"the search did not settle on a peak within "
                          f"{s.refine_max_iterations} refinements (last at "
                          f"{A0.amplitude_pct:.1f} %FSH)")

    async def _time_of_flight(self, final: Shot) -> TimeOfFlight:
        tofs = final.tof_ns * 1e-9
        gate = TimeOfFlight(float(np.mean(tofs)),
                            float(np.std(tofs, ddof=1) / math.sqrt(len(tofs)))
                            if len(tofs) > 1 else 1e-9, "gate")
        if self.settings.tof_method == "gate":
            return gate
        _, t0_ns, samples = await self.digitizer.read_ascan()
        dt = 1.0 / SAMPLE_RATE_HZ
        if self.reference_echo is None:
            self.reference_echo = ReferenceEcho.from_ascan(samples, t0_ns * 1e-9, dt)
        return tof_from_ascan(samples, t0_ns * 1e-9, dt, self.reference_echo)


# ----------------------------------------------------------- geometry (offloaded: plain
# functions of plain data, uscald.offload)
def standoff(robot: RobotModel, centre: Prediction, zero_deg: Array,
             back_mm: float) -> Prediction | None:
    """The predicted pose moved back along the beam by `back_mm` (closer if negative)."""
    if back_mm == 0:
        return centre
    u = centre.beam
    dq = np.radians(zero_deg)
    q0 = np.radians(centre.joints_deg) + dq
    T = robot.flange(q0)
    T[:3, 3] -= back_mm * u
    q, ok = robot.inverse(T, q0)
    q_enc = np.degrees(q - dq)
    if not ok or not robot.within_limits(q_enc):
        return None
    return replace(centre, joints_deg=q_enc, water_path_mm=centre.water_path_mm + back_mm,
                   face_point_mm=centre.face_point_mm - back_mm * u)


def tilt_targets(robot: RobotModel, block: CalibrationBlock, centre: Prediction,
                 zero_deg: Array, tilts_deg: Array,
                 back_mm: Array | None = None) -> tuple[Array, np.ndarray]:
    """Encoder targets that turn the tool by tilts (k, 2) deg about the face centre,
    about two axes normal to the predicted beam, the tool first moved back along the
    beam by `back_mm` (k,) where given; and which of them are reachable."""
    u = centre.beam
    e1, e2 = tilt_axes(block, u)
    dq = np.radians(zero_deg)
    q0 = np.radians(centre.joints_deg) + dq
    F0 = robot.flange(q0)
    tilts = np.radians(np.atleast_2d(tilts_deg))
    back = np.zeros(len(tilts)) if back_mm is None else np.asarray(back_mm, dtype=float)
    p = centre.face_point_mm[None, :] - back[:, None] * u  # the face centre, moved back
    k = len(tilts)
    R = rotvec_to_matrix(tilts[:, :1] * e1 + tilts[:, 1:] * e2)
    # The tilted targets, and the untilted ones at the same standoffs to judge the
    # wrist's turn against: one batch of inverse kinematics.
    T = np.repeat(F0[None], 2 * k, axis=0)
    T[:k, :3, :3] = R @ F0[:3, :3]
    T[:k, :3, 3] = p + np.einsum("kij,kj->ki", R, F0[:3, 3] - back[:, None] * u - p)
    T[k:, :3, 3] = F0[:3, 3] - back[:, None] * u
    q, ok = robot.inverse(T, np.repeat(q0[None], 2 * k, axis=0))
    q_all = np.degrees(q - dq)
    q_enc, q_ref = q_all[:k], q_all[k:]
    # Near the wrist singularity a small tilt takes large, opposite turns of J4 and J6,
    # which the real arm (its zero not yet known) would not follow as the model does:
    # such a target is refused, as one outside the limits is.
    turn = np.max(np.abs(q_enc - q_ref), axis=1)
    sane = turn <= MAX_TURN_PER_TILT * np.degrees(np.linalg.norm(tilts, axis=1)) + 1.0
    ok = ok[:k] & ok[k:] & robot.within_limits(q_enc) & sane
    return q_enc, ok


def cone_targets(robot: RobotModel, mount: TransducerMount, block: CalibrationBlock,
                 centre: Prediction, zero_deg: Array, P: Array, backs: list[float]
                 ) -> list[tuple[np.ndarray, Array, Array, np.ndarray]]:
    """Per pass over the cone: its points, standoffs, joint targets and reachability."""
    return [(idx, bk, *tilt_targets(robot, block, centre, zero_deg, P[idx], bk))
            for idx, bk in _passes(mount, block, centre, P, backs)]


def _passes(mount: TransducerMount, block: CalibrationBlock, centre: Prediction, P: Array,
            backs: list[float]) -> list[tuple[np.ndarray, Array]]:
    """Which cone points (indices) to look at from which standoff (mm back along the
    beam, per point): without a joint covariance, every point from every standoff
    window; with one, each point from the farthest standoff whose window reaches
    the nearest face the conditional water path allows (2.2 sigma), and from the
    next window too where one does not cover it. Never nearer nor farther than the
    marginal standoffs go."""
    everyone = np.arange(len(P))
    cond = conditional_water_path(block, centre, P) if len(backs) > 1 else None
    if cond is None:
        return [(everyone, np.full(len(P), b)) for b in backs]
    mean, sig = cond
    m = mount
    w_lo, w_hi = m.water_path_min_mm + 5.0, m.water_path_max_mm - 5.0
    width = w_hi - w_lo
    k = 2.2 * sig
    first = w_lo - (mean - k)
    windows = 1 + math.ceil(max(0.0, 2 * k - width) / (width - 10.0))
    return [(everyone, np.clip(first - j * (width - 10.0), min(backs), max(backs)))
            for j in range(windows)]


def tilt_axes(block: CalibrationBlock, u: Array) -> tuple[Array, Array]:
    """The search's two tilt axes normal to the beam `u`: the face's first tangent made
    normal to the beam, and the beam cross it."""
    t1, _ = block.tangents(_face_of(block, u))
    e1 = unit(t1 - (t1 @ u) * u)
    return e1, np.cross(u, e1)


def conditional_water_path(block: CalibrationBlock, centre: Prediction,
                           tilts_deg: Array) -> tuple[Array, float] | None:
    """Where the face is if normal incidence lies at each tilt (k, 2) deg from `centre`:
    the water path's mean (k,) and sigma (mm), conditioned on the beam's direction
    error, from the prediction's joint covariance (both errors come from one zero: a
    Gaussian's conditional, mean = L + C_Ld C_dd^-1 z_d). None without a covariance."""
    C = centre.covariance
    if C is None or np.linalg.cond(C[:2, :2]) > 1e12:
        return None
    u = centre.beam
    e1, e2 = tilt_axes(block, u)
    t1, t2 = block.tangents(_face_of(block, u))
    # A tilt w (rad) turns the beam by w x u; normal incidence at w means the beam's
    # error along the face's tangents is -M w.
    M = np.array([[t @ np.cross(e, u) for e in (e1, e2)] for t in (t1, t2)])
    zd = -np.radians(np.atleast_2d(tilts_deg)) @ M.T
    K = np.linalg.solve(C[:2, :2], C[:2, 2])
    mean: Array = centre.water_path_mm + zd @ K
    return mean, math.sqrt(max(float(C[2, 2] - C[2, :2] @ K), 0.0))


def _key(tilt: Tilt) -> Tilt:
    return (round(tilt[0], 6), round(tilt[1], 6))


def _face_of(block: CalibrationBlock, beam: Array) -> int:
    return int(np.argmax(-block.face_normals @ beam))
