"""What the tool and block errors that uscald cannot (or does not) estimate do.

Noise `none` (so that every effect shows alone), the demo cell, fixed joint offsets,
one error at a time:

1. out-of-plane beam squint: indistinguishable from joint 6's offset (docs/method.md,
   section 6). Expect joint 6 to absorb it one for one, the beam's direction to stay
   right at every pose, the tool point to move by (distance from joint 6's axis) x squint.
2. block yaw (about base z): indistinguishable from joint 1's offset. Expect joint 1
   to absorb it one for one.
3. face position error (1 mm, any direction): its along-beam part moves the planes, its
   lateral part is invisible at normal incidence. Expect no effect on the offsets.
4. block tilt about base x and y (its levelling): biases the offsets unless estimated
   (IdentificationOptions(estimate_block_tilt=("x", "y"))); estimating it costs
   precision on joint 2 (tilt about y is nearly joint 2's rotation): sigma printed from
   a realistic-noise run.
"""

from __future__ import annotations

import numpy as np

from uscald.config import load_cell, load_robot
from uscald.geometry import CalibrationBlock
from uscald.identification.model import IdentificationOptions
from uscald.procedure import calibrate
from uscald.sim.twin import GeometricTwin, HiddenTruth, noise_profile
from uscald.verification import commanded, verification_plan

OFFSETS = np.array([2.0, -3.0, 1.5, 4.0, -2.5, 3.0])
ROBOT = load_robot()
CELL = load_cell()
MOUNT, BLOCK = CELL.transducer.to_mount(), CELL.block.to_block()
TEACH = [(np.array(t.joints_deg), t.face) for t in CELL.teach]
PLAN = verification_plan(ROBOT, MOUNT, BLOCK, np.array(CELL.verification_reference_deg))


def truth_with(squint=(0.0, 0.0), face_err=(0.0, 0.0, 0.0), tilt_deg=(0.0, 0.0, 0.0)):  # type: ignore[no-untyped-def]
    b = CalibrationBlock(BLOCK.corner_mm, BLOCK.normals, BLOCK.size_mm, np.radians(tilt_deg))
    m = MOUNT.with_errors(np.radians(squint[0]), np.radians(squint[1]), np.array(face_err))
    return HiddenTruth(OFFSETS, b, m, squint, np.array(face_err))


def run(truth: HiddenTruth, options: IdentificationOptions | None = None, noise: str = "none"):  # type: ignore[no-untyped-def]
    twin = GeometricTwin(ROBOT, truth, noise_profile(noise), 0)
    res = calibrate(ROBOT, MOUNT, BLOCK, TEACH, twin, options=options).result
    q = commanded(ROBOT, PLAN, res.offsets_deg)
    tcp = np.max(np.linalg.norm(twin.true_point(q, MOUNT.face_mm) - PLAN.targets_mm, axis=1))
    # beam direction at the verification poses: really, and as the calibrated model says
    u_true = ROBOT.flange(np.radians(q + truth.offsets_deg))[:, :3, :3] @ truth.mount.beam
    sq = np.radians(res.parameter("squint_in_plane").value)
    u_model = ROBOT.flange(np.radians(q + res.offsets_deg))[:, :3, :3] @ MOUNT.squinted_beam(
        sq, 0.0
    )
    beam = np.degrees(np.max(np.arccos(np.clip(np.sum(u_true * u_model, 1), -1, 1))))
    return res.offsets_deg - truth.offsets_deg, tcp, beam, res


def main() -> None:
    print("1. out-of-plane squint (deg): error of each offset J1..J6 (deg) | tool-point "
          "deviation at the 20 verification poses | beam-direction error")
    for chi in (0.0, 0.05, 0.1, 0.3):
        e, tcp, beam, _ = run(truth_with(squint=(0.1, chi)))
        print(f"   squint {chi:4.2f}: " + " ".join(f"{v:+.4f}" for v in e)
              + f" | {tcp:.3f} mm | {beam:.1e} deg")
    print("2. block yaw (deg): error of each offset J1..J6 (deg) | tool-point deviation")
    for yaw in (0.05, 0.2):
        e, tcp, _, _ = run(truth_with(tilt_deg=(0.0, 0.0, yaw)))
        print(f"   yaw {yaw:4.2f}: " + " ".join(f"{v:+.4f}" for v in e) + f" | {tcp:.3f} mm")
    print("3. face position error (mm): max |offset error| | tool-point deviation")
    for fe in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)):
        e, tcp, _, _ = run(truth_with(face_err=fe))
        print(f"   face error {fe}: {np.abs(e).max():.1e} deg | {tcp:.1e} mm")
    print("4. block tilt (deg, about base x, y): max |offset error| and tool-point deviation,"
          " tilt not estimated | estimated")
    tilt_opts = IdentificationOptions(estimate_block_tilt=("x", "y"))
    for tilt in ((0.01, 0.0, 0.0), (0.05, 0.0, 0.0), (0.0, 0.1, 0.0), (0.1, -0.1, 0.0)):
        e0, t0, _, _ = run(truth_with(tilt_deg=tilt))
        e1, t1, _, _ = run(truth_with(tilt_deg=tilt), tilt_opts)
        print(f"   tilt {tilt[:2]}: {np.abs(e0).max():.4f} deg, {t0:.3f} mm | "
              f"{np.abs(e1).max():.1e} deg, {t1:.1e} mm")
    _, _, _, r0 = run(truth_with(), noise="realistic")
    _, _, _, r1 = run(truth_with(), tilt_opts, noise="realistic")
    print("   sigma J1..J6 (deg), realistic noise, tilt not estimated: "
          + " ".join(f"{v:.4f}" for v in r0.offset_sigma_deg))
    print("   sigma J1..J6 (deg), realistic noise, tilt estimated:     "
          + " ".join(f"{v:.4f}" for v in r1.offset_sigma_deg))
    rho = [c for c in r1.correlations if "block_tilt" in c[0] + c[1]]
    print(f"   correlations with the tilt: {[(a, b, round(c, 3)) for a, b, c in rho]}")


if __name__ == "__main__":
    main()
