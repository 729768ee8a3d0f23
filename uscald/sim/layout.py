"""Where to put the block so that one arm posture sees all three faces.

The paper's arm step (section 4.2.1) keeps joints 1-3 at the calibration pose and turns
only the wrist to face each of the three faces, so the block must sit where the wrist
alone can reach normal incidence on each face with the beam landing on it. This finds
such a placement for a given arm posture: the set-up step an operator does by hand.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from uscald.geometry import CalibrationBlock, TransducerMount
from uscald.kinematics import Array, RobotModel, aim_wrist


@dataclass(frozen=True)
class BlockPlacement:
    block: CalibrationBlock
    wrist_deg: Array  # (3, 3): the wrist (J4-J6) aimed at each face
    margin_mm: float


def _face_frame(normals: Array, k: int) -> tuple[Array, Array, Array]:
    others = [j for j in range(3) if j != k]
    return -normals[k], normals[others[0]], normals[others[1]]


def place_block(
    robot: RobotModel,
    mount: TransducerMount,
    q_deg: Array,
    *,
    size_mm: float = 250.0,
    water_path_mm: float = 60.0,
    offsets_deg: Array | None = None,
    wrist_steps: int = 8,
) -> BlockPlacement:
    """A block (axis-aligned faces) whose three faces the wrist reaches from arm posture
    q_deg[:3]. `offsets_deg` places it for the real arm (the twin's truth) rather than
    the nominal one. Raises ValueError if no placement keeps every hit on its face."""
    dq = np.radians(np.zeros(6) if offsets_deg is None else np.asarray(offsets_deg))
    q0 = np.radians(np.asarray(q_deg, dtype=float))
    grid = np.radians(np.linspace(-180, 180, wrist_steps, endpoint=False))
    best: BlockPlacement | None = None
    # Face k's aims depend only on its own normal: find them once per signed axis.
    reach: dict[tuple[int, float], list[tuple[Array, Array, Array]]] = {}
    for k, sign in itertools.product(range(3), (-1.0, 1.0)):
        n = np.zeros(3)
        n[k] = sign
        d = -n
        t1, t2 = np.eye(3)[[j for j in range(3) if j != k]]
        found: list[tuple[Array, Array, Array]] = []
        for a4, a6 in itertools.product(grid, grid):
            start = q0 + dq
            start[3], start[5] = q0[3] + a4, q0[5] + a6
            q = aim_wrist(robot, start, mount.beam, d, t1, t2)
            if q is None:
                continue
            q_enc = np.degrees(q - dq)
            q_enc[3:] = (q_enc[3:] + 180.0) % 360.0 - 180.0
            if not robot.within_limits(q_enc) or abs(np.cos(np.radians(q_enc[4]))) < 0.25:
                continue
            F = robot.flange(np.radians(q_enc) + dq)
            p = F[:3, 3] + F[:3, :3] @ mount.face_mm
            hit = p + water_path_mm * d
            if all(np.linalg.norm(hit - f[2]) > 10.0 for f in found):
                found.append((q_enc, p, hit))
        reach[(k, sign)] = found[:12]
    for signs in itertools.product((-1.0, 1.0), repeat=3):
        N = np.diag(signs)
        aims = [reach[(k, signs[k])] for k in range(3)]
        if not all(aims):
            continue
        for combo in itertools.product(*aims):
            # Face k's plane through its hit point fixes the corner's k-th coordinate.
            corner = np.array([combo[k][2][k] for k in range(3)])
            block = CalibrationBlock(corner, N, size_mm)
            margin = min(_margin(block, k, combo[k][2]) for k in range(3))
            if best is None or margin > best.margin_mm:
                wr = np.array([c[0][3:] for c in combo])
                best = BlockPlacement(block, wr, margin)
    if best is None or best.margin_mm <= 0:
        raise ValueError("no block placement lets the wrist alone see all three faces")
    return best


def _margin(block: CalibrationBlock, face: int, hit: Array) -> float:
    N = block.face_normals
    rel = hit - block.corner_mm
    depths = [-(N[j] @ rel) for j in range(3) if j != face]
    return float(min(min(dd, block.size_mm - dd) for dd in depths))
