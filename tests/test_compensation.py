"""Compensated targets (uscald.compensation): the joints to command, and the Cartesian
targets for the controller's nominal kinematics, that reach each target under the
calibrated model; through `uscald compensate` offline, and POST /api/v1/compensate and
the export route of a daemon."""

from __future__ import annotations

import asyncio
import json
from typing import Any

import httpx
import numpy as np
import pytest
from calibrated_results import calibrated
from service_daemon import API, AUTH, SHORT_RUN, TOKEN, Daemon, free_port, write_config

from uscald.cli import main
from uscald.cli.products import EXIT_TARGETS_FAILED
from uscald.compensation import CalibratedCell, Target, compensate, pose_matrix, pose_values
from uscald.config import load_robot
from uscald.deployment import sample_scan_poses
from uscald.identification.observations import JOINT_NAMES
from uscald.service.store import Store

TOOL = np.array([30.0, 0.0, 120.0, 0.0, 90.0, 0.0])  # the demo's transducer, x along z


@pytest.fixture(scope="module")
def cal(robot) -> CalibratedCell:  # type: ignore[no-untyped-def]
    res = calibrated(7, 0.3, 0.02)
    before = np.array([0.3, -0.1, 0.2, -0.2, 0.1, 0.4])
    held = before + res.offsets_deg + np.array([0.02, -0.01, 0.03, -0.02, 0.01, 0.02])
    return CalibratedCell(robot, res, before, held)


@pytest.fixture(scope="module")
def poses(robot, cell) -> np.ndarray:  # type: ignore[no-untyped-def]
    q = sample_scan_poses(robot, cell.transducer.to_mount(), cell.scan_volume_of())[:60]
    out: np.ndarray = robot.flange(np.radians(q)) @ pose_matrix(TOOL)
    return out


def test_every_pose_is_reached_under_the_calibrated_model(robot, cell, cal, poses) -> None:  # type: ignore[no-untyped-def]
    targets = [Target(f"p{i}", pose=pose_values(T)) for i, T in enumerate(poses)]
    out = compensate(cal, targets, TOOL, np.array(cell.verification_reference_deg))
    assert all(c.ok for c in out), [c.error for c in out if not c.ok]
    conv = robot.convention
    tool_inv = np.linalg.inv(pose_matrix(TOOL))
    cmd = conv.to_model(np.array([c.joints_deg for c in out]))
    # the arm's true links are the command plus the zero the held correction misses
    F = cal.arm.flange(np.radians(cmd + cal.zero_deg))
    assert np.abs(F[:, :3, 3] - (poses @ tool_inv)[:, :3, 3]).max() < 1e-6
    assert np.abs(F[:, :3, :3] - (poses @ tool_inv)[:, :3, :3]).max() < 1e-9
    # not the nominal answer: the calibration moves them
    nominal = conv.to_model(np.array([c.nominal_joints_deg for c in out]))
    assert np.abs(cmd - nominal).max() > 1e-3
    # the Cartesian target, as the nominal controller solves it next to its own solution,
    # gives the compensated joints back
    pre = np.array([pose_matrix(c.pose) for c in out]) @ tool_inv
    q, ok = robot.inverse(pre, np.radians(nominal))
    assert ok.all() and np.abs(np.degrees(q) - cmd).max() < 1e-7


def test_joint_targets_reach_the_pose_the_program_meant(robot, cal, poses) -> None:  # type: ignore[no-untyped-def]
    conv = robot.convention
    q_model = np.degrees(robot.inverse(poses @ np.linalg.inv(pose_matrix(TOOL)),
                                       np.radians(np.tile([0.0, 45, 20, -135.8, 18.5, 17.1],
                                                          (len(poses), 1))))[0])
    targets = [Target(f"j{i}", joints_deg=conv.to_controller(q)) for i, q in enumerate(q_model)]
    out = compensate(cal, targets)
    assert all(c.ok for c in out)
    cmd = conv.to_model(np.array([c.joints_deg for c in out]))
    assert np.abs(cal.arm.flange(np.radians(cmd + cal.zero_deg))
                  - robot.flange(np.radians(q_model))).max() < 1e-8


def test_no_deltas_held_as_identified_changes_nothing(robot, cell, poses) -> None:  # type: ignore[no-untyped-def]
    res = calibrated(8, 0.0, 0.0)
    cc = CalibratedCell(robot, res, np.zeros(6), res.offsets_deg)
    out = compensate(cc, [Target("p", pose=pose_values(poses[0]))], TOOL,
                     np.array(cell.verification_reference_deg))
    assert np.allclose(out[0].joints_deg, out[0].nominal_joints_deg, atol=1e-9)
    assert np.allclose(out[0].pose, pose_values(poses[0]), atol=1e-7)


def test_each_bad_target_is_named_with_its_reason(robot, cell, cal, poses) -> None:  # type: ignore[no-untyped-def]
    conv = robot.convention
    lo, hi = conv.limits_to_controller(np.array(robot.joint_min_deg),
                                       np.array(robot.joint_max_deg))
    edge = conv.to_controller(np.array(cell.verification_reference_deg))
    # J1 (its convention the model's) where the encoders' target, the command less the
    # correction held, ends 0.05 deg beyond its range
    edge[0] = hi[0] + (cal.measured_on_deg + cal.result.offsets_deg)[0] + 0.05
    targets = [Target("good", pose=pose_values(poses[0])),
               Target("far", pose=np.array([4000.0, 0.0, 0.0, 0.0, 0.0, 0.0])),
               Target("edge", joints_deg=edge)]
    out = compensate(cal, targets, TOOL, np.array(cell.verification_reference_deg))
    assert [c.ok for c in out] == [True, False, False]
    assert out[1].error is not None and out[1].error.startswith(
        "target 'far': no joint solution of the controller's kinematics")
    assert out[2].error is not None and "target 'edge': the encoders' target" in out[2].error
    assert "J1 = " in out[2].error and f"[{lo[0]:g}, {hi[0]:g}]" in out[2].error


def stored_result(robot, cal: CalibratedCell) -> dict[str, Any]:  # type: ignore[no-untyped-def]
    """A succeeded run's result as the daemon stores it (the fields compensation reads)."""
    written = cal.held_deg - cal.measured_on_deg
    return {
        "offsets_deg": dict(zip(JOINT_NAMES, map(float, cal.result.offsets_deg), strict=True)),
        "offset_sigma_deg": dict.fromkeys(JOINT_NAMES, 0.001),
        "correction_offsets_deg": dict(zip(JOINT_NAMES, map(float, written), strict=True)),
        "parameters": [{"name": p.name, "value": p.value, "sigma": p.sigma, "unit": p.unit}
                       for p in cal.result.parameters],
        "correction_before": {"version": 0, "values_deg": [0.0] * 6},
        "proposed_correction_deg": [float(v) for v in written]}


def test_uscald_compensate_offline_on_a_saved_run(robot, cal, poses, tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    cc = CalibratedCell(robot, cal.result, np.zeros(6), cal.held_deg - cal.measured_on_deg)
    (tmp_path / "run.json").write_text(json.dumps(
        [{"id": "older", "state": "succeeded", "result": stored_result(robot, cc)}]))
    rows = ["name,x_mm,y_mm,z_mm,rx_deg,ry_deg,rz_deg"]
    rows += [f"p{i}," + ",".join(repr(float(v)) for v in pose_values(T))
             for i, T in enumerate(poses[:5])]
    rows.append("far,4000,0,0,0,0,0")
    (tmp_path / "t.csv").write_text("\n".join(rows) + "\n")
    args = ["compensate", str(tmp_path / "t.csv"), "--result", str(tmp_path / "run.json"),
            "--tool", ",".join(str(v) for v in TOOL), "--json"]
    # a list of runs none of which was applied: no calibration yet
    assert main(args) == 2
    assert "none of its 1 runs was applied (no calibration yet)" in capsys.readouterr().err
    (tmp_path / "run.json").write_text(json.dumps(
        {"id": "r1", "state": "succeeded", "result": stored_result(robot, cc)}))
    assert main(args) == EXIT_TARGETS_FAILED
    cap = capsys.readouterr()
    out = json.loads(cap.out)
    assert out["reached"] == 5 and out["failed"] == 1
    assert "uscald: error: target 'far': no joint solution" in cap.err
    want = compensate(cc, [Target(f"p{i}", pose=pose_values(T)) for i, T in enumerate(poses[:5])],
                      TOOL, np.array([0.0, 45.0, 20.0, -135.8, 18.5, 17.1]))
    assert np.allclose([r["joints_deg"] for r in out["results"][:5]],
                       [c.joints_deg for c in want], atol=1e-9)
    # a malformed file names the line and the column
    (tmp_path / "bad.csv").write_text("name,x_mm,y_mm,z_mm,rx_deg,ry_deg,rz_deg\np,1,2,x,4,5,6\n")
    assert main(["compensate", str(tmp_path / "bad.csv"), "--result",
                 str(tmp_path / "run.json")]) == 2
    assert "line 2, column z_mm: 'x' is not a number" in capsys.readouterr().err


def test_the_daemon_compensates_for_its_correction(robot, cal, poses, tmp_path, daemons,
                                                   capsys) -> None:  # type: ignore[no-untyped-def]
    state = tmp_path / "state"
    cc = CalibratedCell(robot, cal.result, np.zeros(6), cal.held_deg - cal.measured_on_deg)

    async def seed() -> None:
        store = Store(state)
        await store.open()
        await store.insert_run({"id": "r1", "state": "succeeded", "options": {},
                                "created_at": 1.0})
        await store.update_run("r1", result=stored_result(robot, cc))
        # its correction: a manual apply is a job that re-solves the run's observations
        # and measures on the block (tests/test_service_apply.py); this run is made up, so
        # its correction is recorded as the last good one, which `restore` writes back,
        # and the run is named in the requests (none was applied)
        held = [float(v) for v in cal.held_deg - cal.measured_on_deg]  # (model angles)
        await store.saw_correction(1, held)
        await store.close()

    asyncio.run(seed())
    port = free_port()
    d = Daemon(write_config(tmp_path / "serve.toml", state, port, fine_poses=SHORT_RUN), port)
    daemons.append(d)
    d.wait_ready()
    c = httpx.Client(base_url=d.base + API, headers=AUTH, timeout=60.0)
    body = {"tool": list(TOOL), "targets": [
        {"name": f"p{i}", "pose": list(pose_values(T))} for i, T in enumerate(poses[:4])]
        + [{"name": "far", "pose": [4000.0, 0, 0, 0, 0, 0]}]}
    r = c.post("/compensate", json=body)
    assert r.status_code == 409 and "no calibration applied yet" in r.json()["message"]
    assert c.post("/compensate", json={"targets": [{"name": "x"}]}).status_code == 422
    r = c.post("/offsets/restore", json={"why": "test"})
    assert r.status_code == 200 and r.json()["version"] == 1, r.text
    body = {**body, "run_id": "r1"}
    r = c.post("/compensate", json=body)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["run_id"] == "r1" and out["correction_version"] == 1
    assert out["reached"] == 4 and out["failed"] == 1
    assert out["results"][4]["error"].startswith("target 'far': no joint solution")
    # for the correction held (the one the run wrote): its zero is the identified less it
    assert out["zero_deg"] == pytest.approx(list(cc.zero_deg), abs=1e-9)
    cmd = robot.convention.to_model(np.array([x["joints_deg"] for x in out["results"][:4]]))
    F = cc.arm.flange(np.radians(cmd + cc.zero_deg))
    assert np.abs(F[:, :3, 3] - (poses[:4] @ np.linalg.inv(pose_matrix(TOOL)))[:, :3, 3]
                  ).max() < 1e-6
    # the export route: the TOML loads back as the calibrated model at the readings
    r = c.get("/calibrations/r1/export", params={"format": "toml"})
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/toml")
    (tmp_path / "m.toml").write_text(r.text)
    back = load_robot(str(tmp_path / "m.toml"))
    q = robot.convention.to_controller(np.array([[10.0, 40, 30, -120, 20, 10]]))
    assert np.abs(back.flange(np.radians(back.convention.to_model(q)))
                  - cc.arm.flange(np.radians(robot.convention.to_model(q) + cc.zero_deg))
                  ).max() < 1e-9
    assert c.get("/calibrations/nope/export").status_code == 404
    # and `uscald export` and `uscald compensate` through it
    assert main(["export", "r1", "--format", "urdf", "-o", str(tmp_path / "m.urdf"),
                 "--url", d.base, "--token", TOKEN]) == 0
    assert "<robot name=" in (tmp_path / "m.urdf").read_text()
    (tmp_path / "t.json").write_text(json.dumps({**body, "targets": body["targets"][:4]}))
    capsys.readouterr()
    assert main(["compensate", str(tmp_path / "t.json"), "--url", d.base, "--token", TOKEN,
                 "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["results"] == out["results"][:4]
