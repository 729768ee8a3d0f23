"""The echo-peak search through the real clients, against the emulated cell's truth."""

from __future__ import annotations

import math
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import replace

import numpy as np
import pytest

from uscald.calibration import DeviceEndpoints, close_devices, open_devices
from uscald.config import CellConfig
from uscald.identification.sequential import Prior, predict_normal_incidence, provisional_zero
from uscald.kinematics import RobotModel
from uscald.search import (
    EchoSearch,
    SearchSettings,
    conditional_water_path,
    hex_rings,
    tilt_targets,
)
from uscald.sim.cell import EmulatedCell
from uscald.sim.echo import echo_geometry


def test_hex_rings_cover_the_cone() -> None:
    s, r = 1.3, 6.0
    pts = np.array(hex_rings(s, r))
    assert np.all(np.hypot(pts[:, 0], pts[:, 1]) <= r + 1e-9)
    # Consecutive points one spacing apart (within a ring) or a ring apart.
    steps = np.hypot(*np.diff(pts, axis=0).T)
    assert np.median(steps) == pytest.approx(s)
    # Every direction within the cone (less the last ring's edge) is within s / sqrt(3).
    rng = np.random.default_rng(0)
    q = rng.uniform(-r, r, (4000, 2))
    q = q[np.hypot(q[:, 0], q[:, 1]) < r - s]
    d = np.min(np.hypot(q[:, None, 0] - pts[None, :, 0], q[:, None, 1] - pts[None, :, 1]),
               axis=1)
    assert d.max() <= s / math.sqrt(3) + 1e-9


@asynccontextmanager
async def _search_rig(robot: RobotModel, cell: CellConfig, seed: int,
                      offsets: np.ndarray | None = None) -> AsyncIterator[tuple]:  # type: ignore[type-arg]
    emu = EmulatedCell(robot, cell, seed, offsets_deg=offsets, can_channel=f"search-{seed}")
    ends = await emu.start()
    devices = await open_devices(robot, DeviceEndpoints.of(ends.as_dict()))
    await devices.pulser.configure(cell.pulser.commands())
    search = EchoSearch(robot, cell.transducer.to_mount(), cell.block.to_block(),
                        devices.controller, devices.pulser, devices.digitizer,
                        settings=SearchSettings(), water_temperature_c=20.0, gain_db=20.0,
                        prf_hz=1000.0)
    try:
        yield emu, search
    finally:
        await close_devices(devices)
        await emu.close()


def true_tilt_deg(emu: EmulatedCell, face: int) -> float:
    """Angle between the real beam and the face's normal, wherever the beam lands."""
    w = emu.world
    R = w.robot.flange(w.true_joints_rad())[:3, :3]
    u = R @ w.truth.mount.beam
    return math.degrees(math.acos(min(1.0, -float(w.truth.block.face_normals[face] @ u))))


def true_incidence_deg(emu: EmulatedCell) -> tuple[int, float]:
    w = emu.world
    g = echo_geometry(w.truth_robot, w.truth.mount, w.truth.block, w.true_joints_rad())
    assert g is not None
    return g.face, math.degrees(g.incidence_rad)


def offsets_tilting_the_beam(robot: RobotModel, cell: CellConfig, seed: int, face: int,
                             lo_deg: float, hi_deg: float) -> np.ndarray:
    """Zero errors within +-5 deg that put the taught pose's beam lo..hi deg off normal."""
    mount, block = cell.transducer.to_mount(), cell.block.to_block()
    rng = np.random.default_rng(seed)
    q = np.radians(cell.teach[face].joints_deg)
    while True:
        off = rng.uniform(-5.0, 5.0, 6)
        u = robot.flange(q + np.radians(off))[:3, :3] @ mount.beam
        tilt = math.degrees(math.acos(-float(block.face_normals[face] @ u)))
        if lo_deg <= tilt <= hi_deg:
            return off


@pytest.mark.parametrize("seed", range(6))
async def test_first_acquisition_from_up_to_10_deg_off_normal(robot, cell, seed: int) -> None:  # type: ignore[no-untyped-def]
    """No prior knowledge, the taught pose of face +z 5 to 10 deg off normal: the search
    acquires, leaves any side lobe and ends at normal incidence."""
    mount, block = cell.transducer.to_mount(), cell.block.to_block()
    lo, hi = (5.0, 7.5) if seed < 3 else (7.5, 10.0)
    offsets = offsets_tilting_the_beam(robot, cell, seed, 2, lo, hi)
    async with _search_rig(robot, cell, 40 + seed, offsets) as (emu, search):
        z = provisional_zero(robot, mount, block, [], prior=Prior(offset_deg=5 / math.sqrt(3)))
        pred = predict_normal_incidence(robot, mount, block, z,
                                        np.array(cell.teach[2].joints_deg), 2)
        assert pred is not None
        # How far off normal the real beam is where the search starts.
        emu.world.arm.encoders_deg = pred.joints_deg
        off = true_tilt_deg(emu, 2)
        peak = await search.find_peak(2, pred, z.offsets_deg)
        face, inc = true_incidence_deg(emu)
        assert face == 2
        assert inc < 0.01, (off, inc)
        assert lo - 0.5 < off < hi + 0.5  # it did start that far off
        assert peak.amplitude_pct > 0.8 * 60.0  # the main lobe, not a side lobe (13 %)
        if off > 0.7:
            assert peak.acquired
        w = emu.world
        g = echo_geometry(w.truth_robot, w.truth.mount, w.truth.block, w.true_joints_rad())
        assert g is not None
        assert abs(peak.water_path_mm - g.water_path_mm) < 0.01 + 0.05 * abs(
            w.truth.thermometer_error_k)  # the thermometer's error scales the path


@pytest.mark.parametrize("seed", range(4))
async def test_a_side_lobe_start_ends_in_the_main_lobe(robot, cell, seed: int) -> None:  # type: ignore[no-untyped-def]
    """Started on the first side lobe's ring (1.1 deg off normal, about 13 % of the
    normal echo), the search ends at normal incidence."""
    mount, block = cell.transducer.to_mount(), cell.block.to_block()
    async with _search_rig(robot, cell, 60 + seed) as (emu, search):
        truth = emu.world.truth
        z = provisional_zero(robot, mount, block, [])
        # A prediction that is exact but for a 1.1 deg tilt in a seeded direction.
        exact = replace(z, x=np.concatenate([np.radians(truth.offsets_deg), z.x[6:]]))
        pred = predict_normal_incidence(robot, mount, block, exact,
                                        np.array(cell.teach[2].joints_deg), 2)
        assert pred is not None
        a = 2 * math.pi * seed / 4
        q, ok = tilt_targets(robot, search.block, pred, exact.offsets_deg,
                             np.array([[1.1 * math.cos(a), 1.1 * math.sin(a)]]))
        assert ok[0]
        side = replace(pred, joints_deg=q[0])
        emu.world.arm.encoders_deg = q[0]
        start = true_tilt_deg(emu, 2)
        assert 0.85 < start < 1.5
        await search.find_peak(2, side, exact.offsets_deg)
        assert true_incidence_deg(emu)[1] < 0.01


def test_where_the_echo_is_says_how_far_the_face_is(robot, cell) -> None:  # type: ignore[no-untyped-def]
    """The first face, no observation yet: zero errors drawn in the cell's +-5 deg put
    normal incidence at some tilt and the face at some water path. Conditioned on the
    tilt, the water path is known to well under half its marginal sigma, and the truth
    lies within the 2.2 sigma the acquisition's windows cover (the linearisation holds
    out to 10 deg of tilt)."""
    from scipy.optimize import fsolve

    mount, block = cell.transducer.to_mount(), cell.block.to_block()
    z = provisional_zero(robot, mount, block, [], prior=Prior(offset_deg=5 / math.sqrt(3)))
    rng = np.random.default_rng(5)
    for t in cell.teach:
        pred = predict_normal_incidence(robot, mount, block, z, np.array(t.joints_deg), t.face)
        assert pred is not None
        n = block.face_normals[t.face]
        t1, t2 = block.tangents(t.face)
        c = float(block.face_offsets_mm[t.face])
        inside, drawn = 0, 0
        for _ in range(60):
            off = np.radians(rng.uniform(-5.0, 5.0, 6))

            def true_beam(w: np.ndarray, pred=pred, off=off):  # type: ignore[no-untyped-def]
                q, _ = tilt_targets(robot, block, pred, z.offsets_deg, np.array([w]))
                F = robot.flange(np.radians(q[0]) + off)
                return F[:3, :3] @ mount.beam, F[:3, 3] + F[:3, :3] @ mount.face_mm

            def tangential(w, true_beam=true_beam, t1=t1, t2=t2):  # type: ignore[no-untyped-def]
                u = true_beam(w)[0]
                return [t1 @ u, t2 @ u]

            w, _, ier, _ = fsolve(tangential, np.zeros(2), full_output=True)
            if ier != 1 or np.hypot(*w) > 10.0:
                continue
            drawn += 1
            L_true = float(n @ true_beam(w)[1]) - c
            cond = conditional_water_path(block, pred, np.array([w]))
            assert cond is not None
            mean, sigma = cond
            inside += abs(L_true - mean[0]) <= 2.2 * sigma
        assert sigma < 0.6 * pred.water_path_sigma_mm, (sigma, pred.water_path_sigma_mm)
        assert drawn >= 40
        assert inside >= 0.95 * drawn, (t.face, inside, drawn)
