"""What the tool and block errors that uscald cannot (or does not) estimate do.

Noise `none`, the demo cell, fixed joint offsets; one error at a time:

1. out-of-plane beam squint: indistinguishable from joint 6's offset (docs/method.md,
   section 6). Expect joint 6 to absorb it one for one, the beam's direction to stay
   right at every pose, and the tool point to move by (distance from joint 6's axis) x
   (squint).
2. face position error (1 mm, any direction): its along-beam part moves the planes, its
   lateral part is invisible at normal incidence. Expect no effect on the offsets.
3. block tilt about base x and y: biases the offsets unless estimated
   (IdentificationOptions(estimate_block_tilt=("x", "y"))).
"""

from __future__ import annotations

import numpy as np

from uscald.config import load_cell, load_robot
from uscald.identification.model import IdentificationOptions
from uscald.procedure import calibrate
from uscald.sim.twin import GeometricTwin, HiddenTruth, noise_profile
from uscald.verification import commanded, verification_plan

OFFSETS = np.array([2.0, -3.0, 1.5, 4.0, -2.5, 3.0])


def run(truth: HiddenTruth, options: IdentificationOptions | None = None):  # type: ignore[no-untyped-def]
    robot = load_robot()
    cell = load_cell()
    mount, block = cell.transducer.to_mount(), cell.block.to_block()
    twin = GeometricTwin(robot, truth, noise_profile("none"), 0)
    teach = [(np.array(t.joints_deg), t.face) for t in cell.teach]
    res = calibrate(robot, mount, block, teach, twin, options=options).result
    plan = verification_plan(robot, mount, block, np.array(cell.verification_reference_deg))
    q = commanded(robot, plan, res.offsets_deg)
    tcp = np.max(np.linalg.norm(twin.true_point(q, mount.face_mm) - plan.targets_mm, axis=1))
    # beam direction at the verification poses: really vs as the calibrated model says
    F_true = robot.flange(np.radians(q + truth.offsets_deg))
    F_model = robot.flange(np.radians(q + res.offsets_deg))
    u_true = F_true[:, :3, :3] @ truth.mount.beam
    sq = res.parameter("squint_in_plane").value
    u_model = F_model[:, :3, :3] @ mount.squinted_beam(np.radians(sq), 0.0)
    beam = np.degrees(np.max(np.arccos(np.clip(np.sum(u_true * u_model, 1), -1, 1))))
    return res.offsets_deg - truth.offsets_deg, tcp, beam


def truth_with(squint=(0.0, 0.0), face_err=(0.0, 0.0, 0.0), tilt_deg=(0.0, 0.0, 0.0)):  # type: ignore[no-untyped-def]
    cell = load_cell()
    mount, block = cell.transducer.to_mount(), cell.block.to_block()
    from uscald.geometry import CalibrationBlock

    b = CalibrationBlock(block.corner_mm, block.normals, block.size_mm, np.radians(tilt_deg))
    m = mount.with_errors(np.radians(squint[0]), np.radians(squint[1]), np.array(face_err))
    return HiddenTruth(OFFSETS, b, m, squint, np.array(face_err))


def main() -> None:
    print("1. out-of-plane squint (deg) -> error of each offset (deg), tool-point deviation "
          "at the verification poses, beam-direction error")
    for chi in (0.0, 0.05, 0.1, 0.3):
        e, tcp, beam = run(truth_with(squint=(0.1, chi)))
        print(f"   squint {chi:4.2f}: offsets error " + " ".join(f"{v:+.4f}" for v in e)
              + f" | tool point {tcp:.3f} mm | beam {beam:.1e} deg")
    print("2. face position error (mm) -> error of each offset (deg)")
    for fe in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)):
        e, tcp, _ = run(truth_with(face_err=fe))
        print(f"   face error {fe}: max |offset error| {np.abs(e).max():.1e} deg | tool point "
              f"{tcp:.1e} mm")
    print("3. block tilt (deg, about base x, y) -> max |offset error| (deg), tool point (mm)")
    for tilt in ((0.05, 0.0, 0.0), (0.0, 0.1, 0.0), (0.1, -0.1, 0.0)):
        e0, t0, _ = run(truth_with(tilt_deg=tilt))
        e1, t1, _ = run(truth_with(tilt_deg=tilt), IdentificationOptions(estimate_block_tilt=("x", "y")))
        print(f"   tilt {tilt[:2]}: not estimated {np.abs(e0).max():.4f} deg, {t0:.3f} mm | "
              f"estimated {np.abs(e1).max():.1e} deg, {t1:.1e} mm")


if __name__ == "__main__":
    main()
