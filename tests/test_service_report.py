"""The run's report through the real daemon (`uscald serve` on the embedded cell): a
succeeded run's page holds its offsets, figures as inline SVG, every stored echo search
and nothing loaded from elsewhere; a failed run's shows the reason and what was
measured; hostile strings are escaped; the offline reader matches; a schema-1 history
is migrated with its observations."""

from __future__ import annotations

import html
import re
import sqlite3
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
from service_daemon import (
    API,
    AUTH,
    SHORT_RUN,
    Daemon,
    apply_run,
    artifacts_dir,
    events,
    free_port,
    strict_cell,
    write_config,
)

from uscald.service.report import render_report, report_from_state
from uscald.service.store import SCHEMA_VERSION, Store

HOSTILE = "<script>alert('x')</script>\"&<img src=x onerror=alert(1)>"


def _no_external(page: str) -> None:
    low = page.lower()
    for bad in ('src="http', "src='http", 'href="http', "href='http", "<script", "<link",
                "<iframe", "@import", "url(http"):
        assert bad not in low, bad


def _run(d: Daemon, body: dict[str, Any]) -> tuple[httpx.Client, str, dict[str, Any]]:
    c = httpx.Client(base_url=d.base + API, headers=AUTH, timeout=120.0)
    r = c.post("/calibrations", json=body)
    assert r.status_code == 202, r.text
    run_id = r.json()["id"]
    end = events(d.base, run_id)[-1][1]
    return c, run_id, end


def test_report_of_a_succeeded_run(tmp_path: Path, daemons: list[Daemon]) -> None:
    port = free_port()
    state = tmp_path / "state"
    d = Daemon(write_config(tmp_path / "ok.toml", state, port, fine_poses=SHORT_RUN), port)
    daemons.append(d)
    d.wait_ready()
    c, run_id, end = _run(d, {"apply": "manual", "why": HOSTILE})
    assert end["state"] == "succeeded", end["failure"]
    obs = c.get(f"/calibrations/{run_id}/observations").json()
    assert obs and all(o["amplitude_map"] for o in obs)  # schema 2 keeps the samples

    assert httpx.get(f"{d.base}{API}/calibrations/{run_id}/report").status_code == 401
    r = c.get(f"/calibrations/{run_id}/report")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/html")
    assert "default-src 'none'" in r.headers["content-security-policy"]
    page = r.text
    (artifacts_dir() / "report-succeeded.html").write_text(page)
    _no_external(page)
    # offsets, sigmas and the new correction as the table shows them
    res = end["result"]
    for j, off in res["offsets_deg"].items():
        assert f"<td>{j}</td><td>+0.00000</td><td>{off:+.5f}</td>" in page
        assert f"{res['offset_sigma_deg'][j]:.2e}" in page
    first, *rest = res["zero_adjustment"]
    for line in rest:
        assert html.escape(line.strip()) in page
    # proposed at the run's end: not the controller's persisted version then
    assert "(persisted: version" in first
    assert "(proposed: not written, not persisted)" in page
    assert "(persisted: version" not in page
    # a manual-apply run's verification is predicted, and not called a dry run's
    verification = page.split("<h2>Verification</h2>")[1].split("</p>")[0]
    assert "predicted" in verification and "dry run" not in verification, verification
    # figures: offsets, residuals, verification (3-D), singular values, searches, paths
    assert page.count("<svg") == 6
    assert "Fig. 6" in page
    # one amplitude map per stored observation, titled by its index, face and phase
    for o in obs:
        assert f"#{o['index']} f{o['face']} {o['phase']} " in page
    assert page.count('<tr><td>') >= len(obs)
    # the hostile `why` of the run's options: escaped, never markup
    assert "<script>alert" not in page and "<img src=x" not in page
    assert "&lt;script&gt;alert(" in page
    # ids of the inline SVGs do not collide
    ids = re.findall(r'\bid="([^"]+)"', page)
    assert len(ids) == len(set(ids))

    # the offline reader (read only, beside the running daemon) renders the same run
    offline = report_from_state(state, run_id)
    for off in res["offsets_deg"].values():
        assert f"{off:+.5f}" in offline
    with pytest.raises(LookupError, match="run nope"):
        report_from_state(state, "nope")
    assert c.get(f"/calibrations/{run_id}").json()["state"] == "succeeded"

    # the page's list: results trimmed to the offsets
    [brief] = c.get("/calibrations", params={"brief": "true"}).json()
    assert set(brief["result"]) == {"offsets_deg", "offset_sigma_deg",
                                    "proposed_correction_deg"}
    assert brief["result"]["offsets_deg"] == res["offsets_deg"]

    r = c.get("/calibrations/nope/report")
    assert r.status_code == 404 and r.json() == {"message": "run nope: no such run"}

    # applied (written, read back, verified, persisted): the report says the version it
    # persisted as, and the verification the apply measured after its write
    applied = apply_run(d.base, run_id)[-1][1]["applied"]
    version = applied["version"]
    assert c.get("/offsets").json()["persisted_version"] == version
    page = c.get(f"/calibrations/{run_id}/report").text
    assert f"(persisted on the controller as version {version})" in page
    assert "(persisted: version" not in page
    v = applied["verification"]
    assert "<h2>Verification measured after the apply</h2>" in page
    assert f"max height error {v['max_abs_height_error_mm']:.4g} mm" in page
    for h in (*v["height_error_mm"], *v["nominal_height_error_mm"]):
        assert f"<td>{h:+.4g}</td>" in page


def _succeeded(run_id: str, t: float, before: list[float], off: list[float]
               ) -> dict[str, Any]:
    joints = [f"J{j + 1}" for j in range(6)]
    return {"id": run_id, "state": "succeeded", "created_at": t, "finished_at": t + 60,
            "result": {"offsets_deg": dict(zip(joints, off, strict=True)),
                       "offset_sigma_deg": dict.fromkeys(joints, 0.002),
                       "correction_before": {"version": 0, "values_deg": before}}}


def test_the_history_plot_is_relative_to_the_factory_zero_with_its_legend_aside() -> None:
    from uscald.service.report import _Figures, history_figure, relative_to_factory_deg

    arm = [4.8, -3.0, 1.5, 0.7, -2.2, 0.3]  # the arm's true offsets from the factory zero
    first = _succeeded("a", 1.0e9, [0.0] * 6, arm)  # on the factory zero: all of it
    # applied, then measured again on top of that correction: (nearly) nothing left
    second = _succeeded("b", 1.0e9 + 3600, arm, [1e-4] * 6)
    for j in range(6):
        assert relative_to_factory_deg(first["result"], j) == pytest.approx(arm[j])
        assert relative_to_factory_deg(second["result"], j) == pytest.approx(arm[j] + 1e-4)
    corrections = [{"version": 0, "values_deg": [0.0] * 6}, {"version": 1, "values_deg": arm}]
    fig = history_figure(_Figures(), [first, second], corrections)
    top = fig.axes[0]
    for j, bars in enumerate(top.containers):  # one joint's runs on one scale
        assert list(bars.lines[0].get_ydata()) == pytest.approx([arm[j], arm[j] + 1e-4])
    assert "relative to the factory zero" in top.get_title()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.text import Text

    canvas = FigureCanvasAgg(fig)
    canvas.draw()  # the constrained layout placed
    renderer = canvas.get_renderer()
    [legend] = fig.legends
    box = legend.get_window_extent(renderer)
    for ax in fig.axes:  # beside the data, never over it
        assert not box.overlaps(ax.get_window_extent(renderer)), ax.get_title()
    texts = [t for t in fig.findobj(Text) if t.get_text() and t.get_visible()]
    assert min(t.get_fontsize() for t in texts) >= 11.0


def test_report_of_a_failed_run_shows_why_and_what_was_measured(
        tmp_path: Path, daemons: list[Daemon]) -> None:
    port = free_port()
    cell = strict_cell(tmp_path / "strict_cell.toml", max_residual_rms_mm=0.0001)
    cfg = write_config(tmp_path / "strict.toml", tmp_path / "state", port, fine_poses=SHORT_RUN)
    with cfg.open("a") as fh:
        fh.write(f'[cell]\nconfig = "{cell}"\n')
    d = Daemon(cfg, port)
    daemons.append(d)
    d.wait_ready()
    c, run_id, end = _run(d, {})
    assert end["state"] == "failed" and end["phase"] == "validate", end
    assert "residual RMS of the water paths" in end["failure"]
    n = end["observations"]
    assert n >= 15
    page = c.get(f"/calibrations/{run_id}/report").text
    (artifacts_dir() / "report-failed.html").write_text(page)
    _no_external(page)
    assert '<h2>Failure</h2><div class="failure">' in page
    failure = page.split('<div class="failure">')[1].split("</div>")[0]
    assert "residual RMS of the water paths (mm)" in failure and "no correction" in failure
    assert "No result" in page
    assert f"Echo searches ({n} observations)" in page
    rows = page.split('<table class="obs">')[1].split("</table>")[0]
    assert rows.count("<tr><td>") == n
    assert page.count("<svg") == 2  # the searches' maps and the water paths


def _hostile_run() -> tuple[dict[str, Any], list[dict[str, Any]]]:
    run = {"id": HOSTILE, "state": "failed", "phase": HOSTILE, "options": {"why": HOSTILE},
           "requested_by": HOSTILE, "created_at": 1.0e9, "started_at": None,
           "finished_at": None, "result": None, "failure": HOSTILE,
           "applied": {"auto_refused": HOSTILE}, "observations": 1}
    obs = [{"index": 0, "phase": HOSTILE, "face": 1, "joints_deg": [0.0] * 6,
            "water_path_mm": 60.0, "water_path_sigma_mm": 0.01, "amplitude_pct": 50.0,
            "precision_deg": 0.01, "moves": 3, "pulses": 10, "taken_at": 1.0e9,
            "acquired": True, "offset_from_prediction_deg": 0.1,
            "amplitude_map": [[0.0, 0.0, 50.0], [0.1, 0.0, 40.0], [0.0, 0.1, 41.0]]}]
    return run, obs


def test_render_report_escapes_every_string() -> None:
    run, obs = _hostile_run()
    page = render_report(run, obs, generated_at=time.time())
    _no_external(page)
    assert "<script>" not in page and "<img" not in page
    # id (title and heading), phase, options, requested_by, failure, auto_refused, and
    # the observation's phase in the table
    assert page.count(html.escape(HOSTILE)) >= 7
    assert "<svg" in page  # the hostile phase only reaches the SVG as escaped text


async def test_a_schema_1_history_is_migrated_with_its_observations(tmp_path: Path) -> None:
    db = sqlite3.connect(tmp_path / "uscald.sqlite3")
    db.executescript("""
        CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
        INSERT INTO meta VALUES ('schema_version', '1');
        CREATE TABLE runs (id TEXT PRIMARY KEY, seq INTEGER NOT NULL UNIQUE,
            state TEXT NOT NULL, phase TEXT, progress REAL NOT NULL DEFAULT 0,
            message TEXT, options TEXT NOT NULL, requested_by TEXT,
            created_at REAL NOT NULL, started_at REAL, finished_at REAL, result TEXT,
            failure TEXT, applied TEXT);
        CREATE TABLE observations (run_id TEXT NOT NULL REFERENCES runs(id),
            idx INTEGER NOT NULL, phase TEXT NOT NULL, face INTEGER NOT NULL,
            joints_deg TEXT NOT NULL, water_path_mm REAL NOT NULL,
            water_path_sigma_mm REAL NOT NULL, amplitude_pct REAL NOT NULL,
            precision_deg REAL NOT NULL, moves INTEGER NOT NULL, pulses INTEGER NOT NULL,
            taken_at REAL NOT NULL, PRIMARY KEY (run_id, idx));
        CREATE TABLE corrections (version INTEGER PRIMARY KEY, values_deg TEXT NOT NULL,
            seen_at REAL NOT NULL);
        CREATE TABLE offset_writes (id INTEGER PRIMARY KEY AUTOINCREMENT, at REAL NOT NULL,
            kind TEXT NOT NULL, run_id TEXT, before_version INTEGER NOT NULL,
            before_deg TEXT NOT NULL, after_version INTEGER, after_deg TEXT,
            ok INTEGER NOT NULL, who TEXT NOT NULL, why TEXT NOT NULL);
        CREATE TABLE audit (id INTEGER PRIMARY KEY AUTOINCREMENT, at REAL NOT NULL,
            who TEXT NOT NULL, method TEXT NOT NULL, path TEXT NOT NULL,
            status INTEGER NOT NULL, detail TEXT);
        INSERT INTO runs (id, seq, state, options, created_at)
            VALUES ('old', 1, 'failed', '{}', 1.0);
        INSERT INTO observations VALUES ('old', 0, 'coarse', 2, '[1,2,3,4,5,6]', 61.5,
            0.01, 55.0, 0.01, 3, 40, 2.0);
    """)
    db.close()
    with pytest.raises(Exception, match="schema version 1"):
        Store.read_only(tmp_path)  # the reader never migrates
    s = Store(tmp_path)
    await s.open()
    assert await s._do(s.schema_version) == SCHEMA_VERSION == 5
    [o] = await s.observations("old")
    assert o["joints_deg"] == [1, 2, 3, 4, 5, 6] and o["water_path_mm"] == 61.5
    assert o["amplitude_map"] is None and o["acquired"] is None
    await s.close()
    page = report_from_state(tmp_path, "old")
    assert "No echo-search samples were stored" in page and "61.500" in page
