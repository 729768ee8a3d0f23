"""The command line as a user meets it: outputs, and one-line errors with exit code 2."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from importlib.metadata import entry_points
from pathlib import Path

import numpy as np
import pytest

from uscald.cli import main


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "uscald", *args], capture_output=True,
                          text=True, timeout=120)


def assert_clean_error(p: subprocess.CompletedProcess[str], pattern: str) -> None:
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert "Traceback" not in p.stderr
    assert pattern in lines[0], lines[0]


def test_console_script_is_declared() -> None:
    eps = entry_points(group="console_scripts")
    assert any(ep.name == "uscald" and ep.value == "uscald.cli:main" for ep in eps)


def test_fk_json(robot) -> None:  # type: ignore[no-untyped-def]
    # the joints as the controller reads them (the paper's pose: the flange points down)
    q = [30.53, 31.15, 109.49, 0, 39.36, 30.54]
    p = run("fk", *map(str, q), "--json")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    q_model = robot.convention.to_model(np.array(q))
    T = robot.flange(np.radians(q_model))
    assert np.allclose(out["position_mm"], T[:3, 3], atol=1e-9)
    assert np.allclose(out["rotation"], T[:3, :3], atol=1e-12)
    assert np.allclose(out["joints_model_deg"], q_model) and out["joints_controller_deg"] == q
    assert np.allclose(np.array(out["rotation"])[:, 2], [0, 0, -1], atol=1e-9)
    # --model: the same pose given in the model's angles
    p = run("fk", *map(str, q_model), "--model", "--json")
    assert np.allclose(json.loads(p.stdout)["position_mm"], T[:3, 3], atol=1e-9)


def test_fk_with_csv_robot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "arm.csv"
    f.write_text("joint,theta_offset_deg,d_mm,a_mm,alpha_deg\n1,0,0,50,-90\n2,-90,50,500,0\n"
                 "3,0,0,0,90\n4,0,-550,0,90\n5,-90,0,0,90\n6,0,215,0,0\n")
    assert main(["fk", "0", "0", "0", "0", "0", "0", "--robot", str(f), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["position_mm"] == pytest.approx([600, 50, 285])


def test_bad_inputs_are_one_line(tmp_path: Path) -> None:
    f = tmp_path / "bad.csv"
    f.write_text("joint,theta_offset_deg,d_mm,alpha_deg\n1,0,0,-90\n")
    assert_clean_error(run("fk", "0", "0", "0", "0", "0", "0", "--robot", str(f)),
                       "missing column a_mm")
    f.write_text("joint,theta_offset_deg,d_mm,a_mm,alpha_deg\n1,0,0,50,-90\n2,-90,NaN,500,0\n"
                 "3,0,0,0,90\n4,0,-550,0,90\n5,-90,0,0,90\n6,0,215,0,0\n")
    assert_clean_error(run("fk", "0", "0", "0", "0", "0", "0", "--robot", str(f)),
                       "column d_mm: 'NaN' is not a finite number")
    assert_clean_error(run("fk", "0", "0", "150", "0", "0", "0"),
                       "J3 = 150.0000 deg is outside its range [-145.0, 145.0] deg")
    assert_clean_error(run("fk", "0", "0", "x", "0", "0", "0"), "'x' is not a number")
    assert_clean_error(run("demo", "--offsets", "1,2,3,4,5"),
                       "needs 6 comma-separated values (J1..J6, deg), got 5")
    assert_clean_error(run("demo", "--fine-poses", "2"), "2 poses: the fine round takes 3 to 200")


def test_demo_json_noise_free() -> None:
    p = run("demo", "--json", "--noise", "none", "--offsets", "1,-2,3,-4,5,-1", "--seed", "3")
    assert p.returncode == 0, p.stderr
    lines = p.stdout.strip().splitlines()
    assert len(lines) == 1
    out = json.loads(lines[0])
    assert out["true_offsets_deg"] == [1, -2, 3, -4, 5, -1]
    # Through the devices even without noise the search stops within its tolerance
    # (refine_tolerance_deg, 0.004 deg): the offsets follow to a fraction of it.
    assert np.max(np.abs(np.subtract(out["estimated_offsets_deg"], out["true_offsets_deg"]))) < 5e-4
    assert out["search_error_deg"]["max"] < 0.005
    assert len(out["offset_sigma_deg"]) == 6
    assert out["verification"]["before_max_mm"] > 10.0
    assert out["verification"]["after_max_mm"] < 5e-3
    # the cell's own kinematics with the correction written: scored by the truth, and
    # measured through the devices beside the compensated joints
    v, mv = out["verification"], out["measured_verification"]
    assert v["compensated_after_max_mm"] == v["after_max_mm"]
    assert v["deployed_after_max_mm"] > 0
    assert mv["measured"] and mv["compensated_max_abs_height_error_mm"] == (
        mv["max_abs_height_error_mm"])
    assert 0 < mv["deployed_max_abs_height_error_mm"] <= v["deployed_after_max_mm"] + 0.01
    for key in ("robot_time_s", "moves", "pulses", "wall_time_s"):
        assert out[key] > 0, key
    assert out["search_precision_deg"] >= 0
    assert out["moves"] >= out["n_observations"] and out["pulses"] >= out["moves"]


def test_demo_is_reproducible_from_seed() -> None:
    # a short fine round: the same draws either way, half the suite's time
    a = json.loads(run("demo", "--json", "--seed", "5", "--fine-poses", "6").stdout)
    b = json.loads(run("demo", "--json", "--seed", "5", "--fine-poses", "6").stdout)
    # what varies: the wall clock's, and the host's share of the robot time (the wait
    # while it computed: docs/search.md, "Robot time")
    assert a.pop("wall_time_s") > 0 and b.pop("wall_time_s") > 0
    for out in (a, b):
        out.pop("robot_time_s")
        out["robot_time"].pop("robot_time_s")
        assert out["robot_time"].pop("host_s") >= 0
    assert a == b
    assert all(abs(v) <= 5 for v in a["true_offsets_deg"])
    # Another seed, another hidden zero (the emulated world drawn as the demo draws it).
    from uscald.config import load_cell, load_robot
    from uscald.sim.world import CellWorld

    other = CellWorld.build(load_robot(), load_cell(), 6).truth.offsets_deg
    assert np.max(np.abs(other - np.array(a["true_offsets_deg"]))) > 0.1


def test_solve_round_trip_and_refusals(tmp_path: Path) -> None:
    f = tmp_path / "obs.json"
    p = run("demo", "--json", "--seed", "2", "--fine-poses", "6", "--save-observations", str(f))
    demo = json.loads(p.stdout)
    s = run("solve", str(f), "--json")
    assert s.returncode == 0, s.stderr
    assert json.loads(s.stdout)["offsets_deg"] == pytest.approx(demo["estimated_offsets_deg"],
                                                                abs=1e-9)
    doc = json.loads(f.read_text())
    few = dict(doc, observations=doc["observations"][:3])
    (tmp_path / "few.json").write_text(json.dumps(few))
    assert_clean_error(run("solve", str(tmp_path / "few.json")),
                       "3 observations give 9 equations for 14 unknowns")
    same = dict(doc, observations=[doc["observations"][0]] * 20)
    (tmp_path / "same.json").write_text(json.dumps(same))
    assert_clean_error(run("solve", str(tmp_path / "same.json")), "degenerate pose set")


def test_first_order_demo_runs_the_paper_method() -> None:
    p = run("demo", "--json", "--method", "first-order", "--noise", "none", "--seed", "1")
    out = json.loads(p.stdout)
    err = np.subtract(out["estimated_offsets_deg"], out["true_offsets_deg"])
    assert out["method"] == "first-order" and out["n_observations"] == 9
    assert 0.2 < err[1] < 0.3  # the paper's chord bias on joint 2 (step/2)
    assert out["verification"]["after_max_mm"] < out["verification"]["before_max_mm"]


def test_sim_process_serves_real_clients(robot) -> None:  # type: ignore[no-untyped-def]
    """`uscald sim` as a developer runs it: endpoints on one JSON line, real clients work,
    SIGINT ends it cleanly."""
    import asyncio
    import signal

    from uscald.devices.controller import ControllerSettings, StaubliController
    from uscald.devices.pulser import PulserReceiver, PulserSettings

    p = subprocess.Popen([sys.executable, "-m", "uscald", "sim", "--seed", "4", "--offsets",
                          "1,2,3,4,5,6"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    try:
        assert p.stdout is not None
        ends = json.loads(p.stdout.readline())

        async def use() -> tuple[np.ndarray, str]:
            c = StaubliController(robot, ControllerSettings(
                motion_port=ends["controller"]["motion_port"],
                state_port=ends["controller"]["state_port"]))
            await c.connect()
            q = await c.read_joints()
            await c.move_joints(q + 0.5, 10.0)
            moved = await c.read_joints() - q
            await c.close()
            pr = PulserReceiver(PulserSettings(ends["pulser"]["url"]))
            await pr.open()
            gain = await pr.set("GN", 26.5)
            await pr.close()
            return moved, gain

        moved, gain = asyncio.run(use())
        assert np.allclose(moved, 0.5, atol=1e-9) and gain == "26.5"
    finally:
        p.send_signal(signal.SIGINT)
        assert p.wait(timeout=10) == 0
        assert p.stderr is not None and "Traceback" not in p.stderr.read()


def _in_process_error(capsys: pytest.CaptureFixture[str], argv: list[str], pattern: str) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert pattern in lines[0], lines[0]


def test_numbers_with_underscores_are_refused(capsys: pytest.CaptureFixture[str]) -> None:
    _in_process_error(capsys, ["fk", "1_0", "0", "0", "0", "0", "0"], "'1_0' is not a number")
    _in_process_error(capsys, ["demo", "--seed", "1_0"], "'1_0' is not a whole number")
    _in_process_error(capsys, ["demo", "--offsets", "0,0,0,0,0,1_0"], "'1_0' is not a number")


def test_demo_offsets_beyond_the_correction_limit(capsys: pytest.CaptureFixture[str]) -> None:
    _in_process_error(capsys, ["demo", "--offsets", "0,0,0,0,0,1000"],
                      "J6 = 1000 deg is beyond the controller's correction limit of +-10 deg")


def test_save_observations_to_a_bad_path_fails_before_the_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import time

    t = time.monotonic()
    _in_process_error(capsys, ["demo", "--save-observations", str(tmp_path / "no" / "o.json")],
                      f"--save-observations {tmp_path / 'no' / 'o.json'}: directory "
                      f"{tmp_path / 'no'} does not exist")
    _in_process_error(capsys, ["demo", "--save-observations", str(tmp_path)], "is a directory")
    assert time.monotonic() - t < 5.0  # no calibration was run first


@pytest.fixture(scope="module")
def obs_doc(robot, block, mount, cell) -> dict:  # type: ignore[no-untyped-def,type-arg]
    from conftest import make_twin, teach_poses

    from uscald.procedure import calibrate
    from uscald.records import save_observations

    twin = make_twin(robot, block, mount, 21, "realistic")
    obs = calibrate(robot, mount, block, teach_poses(cell), twin).observations
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "o.json"
        save_observations(f, "demo_cell", obs)
        doc: dict = json.loads(f.read_text())  # type: ignore[type-arg]
    return doc


def _solve_error(tmp_path: Path, capsys: pytest.CaptureFixture[str], doc: dict,  # type: ignore[type-arg]
                 pattern: str) -> None:
    f = tmp_path / "bad.json"
    f.write_text(json.dumps(doc))
    _in_process_error(capsys, ["solve", str(f)], pattern)


def test_solve_refuses_bad_observation_files(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], obs_doc: dict  # type: ignore[type-arg]
) -> None:
    import copy

    for face in (True, "0", 1.0):
        doc = copy.deepcopy(obs_doc)
        doc["observations"][4]["face"] = face
        _solve_error(tmp_path, capsys, doc, "observations.4.face: Input should be a valid "
                     "integer")
    doc = copy.deepcopy(obs_doc)
    doc["observations"][2]["joints_deg"][0] = 1e6
    _solve_error(tmp_path, capsys, doc,
                 "observation 2: J1 = 1000000.0000 deg is outside its range [-180.0, 180.0]")
    doc = copy.deepcopy(obs_doc)
    doc["observations"][2]["water_path_mm"] = 900.0
    _solve_error(tmp_path, capsys, doc, "observation 2: water path 900 mm is outside the "
                 "transducer's range [20, 150] mm")
    doc = dict(obs_doc, observations=obs_doc["observations"][:5])
    _solve_error(tmp_path, capsys, doc, "5 observations give 15 equations for 14 unknowns")


def test_solve_names_a_mislabelled_face_and_an_outlier(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], obs_doc: dict  # type: ignore[type-arg]
) -> None:
    import copy

    doc = copy.deepcopy(obs_doc)
    k = doc["observations"][30]["face"]
    doc["observations"][30]["face"] = (k + 1) % 3
    _solve_error(tmp_path, capsys, doc,
                 f"observation 30 is labelled face {(k + 1) % 3} but fits face {k}")
    doc = copy.deepcopy(obs_doc)
    doc["observations"][12]["water_path_mm"] += 5.0
    _solve_error(tmp_path, capsys, doc, "observation 12 (face")
    _solve_error(tmp_path, capsys, doc, "is an outlier: its water path reads")


def test_solve_numeric_warnings_are_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], obs_doc: dict,  # type: ignore[type-arg]
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import warnings

    import uscald.identification.weighting as weighting

    real = weighting.identify_with_redundancy

    def noisy(*a, **k):  # type: ignore[no-untyped-def]
        warnings.warn("overflow encountered in multiply", RuntimeWarning, stacklevel=1)
        np.float64(1e308) * 10  # numpy's own RuntimeWarning
        return real(*a, **k)

    monkeypatch.setattr(weighting, "identify_with_redundancy", noisy)
    f = tmp_path / "o.json"
    f.write_text(json.dumps(obs_doc))
    assert main(["solve", str(f)]) == 0
    out, err = capsys.readouterr()
    assert err == ""
    lines = [ln for ln in out.splitlines() if "numeric warning" in ln]
    # Two per fit; the weights take several fits.
    assert len(lines) == 1
    assert re.fullmatch(r"warning: \d+ numeric warning\(s\) during the solve, first: "
                        r"overflow encountered in multiply", lines[0])
