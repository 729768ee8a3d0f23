"""The status page in a real headless browser (Debian's Chromium, driven by Playwright):
`uscald serve --config config/emulated.toml`, the token entered on the page, a run
started from the page and followed live to success, the run in the list, its report
opened, the offsets history drawn; screenshots kept in the test-artifact directory
($USCALD_TEST_ARTIFACTS, else test-artifacts/)."""

from __future__ import annotations

import os
import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from service_daemon import AUTH, ROOT, SHORT_RUN, TOKEN, Daemon, artifacts_dir, free_port

CHROMIUM = Path("/usr/bin/chromium")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def _need_browser() -> Any:
    """Playwright's sync API and Chromium; missing: a skip here, a failure in CI."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        sync_playwright = None
    missing = []
    if sync_playwright is None:
        missing.append("the playwright package (the test extras)")
    if not CHROMIUM.exists():
        missing.append(f"{CHROMIUM} (apt-get install chromium)")
    if missing:
        why = "no browser to test the status page in: missing " + " and ".join(missing)
        if os.environ.get("CI"):
            pytest.fail(why + " (CI must have them: .ci/run installs them)")
        pytest.skip(why)
    return sync_playwright


@pytest.fixture
def page_of() -> Iterator[Any]:
    sync_playwright = _need_browser()
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=FLAGS)
        try:
            yield browser
        finally:
            browser.close()


def test_status_page_follows_a_run_started_from_it(tmp_path: Path, daemons: list[Daemon],
                                                    page_of: Any) -> None:
    port = free_port()
    d = Daemon(ROOT / "config" / "emulated.toml", port,
               env={"USCALD_SERVER__PORT": str(port), "STATE_DIRECTORY": str(tmp_path),
                    "USCALD_CALIBRATION__FINE_POSES": str(SHORT_RUN)},
               log=tmp_path / "serve.log")
    daemons.append(d)
    d.wait_ready()
    out = artifacts_dir()
    ctx = page_of.new_context(viewport={"width": 1280, "height": 1000})
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(d.base + "/")
    # the open shell: health shown, no data until the token is given
    # (functions, not expressions: the page's CSP allows no eval of strings)
    page.wait_for_function("() => document.getElementById('health').textContent === 'ok'")
    page.wait_for_function("() => document.getElementById('message').textContent"
                           ".includes('enter the API token')")
    assert page.locator("#devices tr[data-device]").count() == 0
    assert TOKEN not in page.content()

    page.fill("#token", TOKEN)
    page.click("#token-use")
    page.wait_for_selector("#devices tr[data-device='digitizer']")
    for dev in ("controller", "pulser", "digitizer"):
        row = page.locator(f"#devices tr[data-device='{dev}']").inner_text()
        assert "connected" in row, row
    assert "water temperature (degC): 20" in page.locator(
        "#devices tr[data-device='pulser']").inner_text()
    assert TOKEN not in page.content()  # kept in sessionStorage, not in the document
    assert page.evaluate("sessionStorage.getItem('uscald-api-token')") == TOKEN

    # the arm moves only once the operator confirmed it: cancelled, nothing started
    page.click("#start")
    page.wait_for_selector("#confirm[open]")
    assert "The arm will move" in page.locator("#confirm-what").inner_text()
    page.click("#confirm-cancel")
    page.wait_for_function("() => document.getElementById('message').textContent"
                           " === 'not started'")
    assert page.locator("#runs tr[data-run]").count() == 0
    page.click("#start")
    page.wait_for_selector("#confirm[open]")
    page.click("#confirm-ok")
    phases: list[str] = []
    progress: list[float] = []
    shot_mid = False
    listed_as: set[str] = set()  # the run's state in the list while it went on
    deadline = time.monotonic() + 180.0
    while True:
        state = page.locator("#run-state").inner_text()
        ph = page.locator("#run-phase").inner_text()
        pr = float(page.eval_on_selector("#run-progress", "e => e.value"))
        if not phases or phases[-1] != ph:
            phases.append(ph)
        progress.append(pr)
        rid = page.locator("#run-id").inner_text()
        listed = page.locator(f"#runs tr[data-run='{rid}'] .badge")
        if rid != "-" and listed.count():
            listed_as.add(listed.inner_text())
        if ph == "fine" and not shot_mid:
            page.screenshot(path=str(out / "status-page-running.png"), full_page=True)
            shot_mid = True
        if state in ("succeeded", "failed", "cancelled"):
            break
        assert time.monotonic() < deadline, f"no end in 180 s: {phases}"
        time.sleep(0.1)
    assert state == "succeeded", page.locator("#run-failure").inner_text()
    run_id = page.locator("#run-id").inner_text()
    # live: the page went through the run's phases in order as they happened
    seen = [p for p in phases if p != "-"]
    order = ["preflight", "teach", "coarse", "fine", "solve", "validate", "verify"]
    assert {"coarse", "fine"} <= set(seen), seen
    assert [order.index(p) for p in seen] == sorted(order.index(p) for p in seen), seen
    assert progress == sorted(progress) and progress[-1] == pytest.approx(1.0)
    assert len({round(p, 3) for p in progress if 0.0 < p < 1.0}) >= 5, progress
    assert int(page.locator("#run-observations").inner_text()) >= 15
    assert listed_as & {"queued", "running"}, listed_as

    # the run in the list, succeeded; the offsets history drawn
    row = page.locator(f"#runs tr[data-run='{run_id}']")
    row.wait_for()
    assert "succeeded" in row.inner_text() and " deg" in row.inner_text()
    page.wait_for_selector(f"#history[data-runs*='{run_id}:succeeded']")
    page.wait_for_function("() => { const i = document.querySelector('#history img');"
                           " return i && i.complete && i.naturalWidth > 0; }")
    page.screenshot(path=str(out / "status-page.png"), full_page=True)

    # its report, fetched with the token and opened from a blob
    with ctx.expect_page() as popup:
        row.locator("button.report").click()
    report = popup.value
    report.wait_for_function("() => document.title.includes('uscald run')",
                             timeout=60_000)
    assert report.locator("h1").inner_text() == f"Calibration run {run_id}"
    assert report.locator("svg").count() >= 5
    report.screenshot(path=str(out / "report-page.png"), full_page=False)
    assert not errors, errors

    _apply_and_roll_back(page, d.base, run_id, out)
    assert not errors, errors

    # forgetting the token empties the page
    page.click("#token-forget")
    assert page.locator("#devices tr").count() == 0
    assert page.evaluate("sessionStorage.getItem('uscald-api-token')") is None
    ctx.close()
    assert (out / "status-page.png").stat().st_size > 10_000


def _confirm_rows(page: Any) -> list[list[str]]:
    return [r.split("\t") for r in page.locator("#confirm-rows tr").all_inner_texts()]


def _apply_and_roll_back(page: Any, base: str, run_id: str, out: Path) -> None:
    """Apply the run from its row, then roll back to version 0, each after a
    confirmation that states the versions and each joint's values before and after (a
    screenshot of each kept); a cancelled confirmation changes nothing."""
    page.wait_for_function("() => document.getElementById('correction-version')"
                           ".textContent === '0'")
    row = page.locator(f"#runs tr[data-run='{run_id}']")
    row.locator("button.apply").click()
    page.wait_for_selector("#confirm[open]")
    what = page.locator("#confirm-what").inner_text()
    assert "version 0 becomes version 1" in what, what
    # the verification after the write moves the arm: said before anything moves
    assert "the arm will move to 20 points 30 mm above the calibration block" in what, what
    rows = _confirm_rows(page)
    assert [r[0] for r in rows] == ["J1", "J2", "J3", "J4", "J5", "J6"], rows
    assert all(float(r[1]) == 0.0 for r in rows)  # from the factory zeros ...
    assert any(abs(float(r[2])) > 0.01 for r in rows)  # ... to the run's correction
    page.screenshot(path=str(out / "status-page-apply-confirm.png"), full_page=True)
    page.click("#confirm-cancel")  # not yet: nothing written
    page.wait_for_function("() => document.getElementById('message').textContent"
                           " === 'not applied'")
    assert page.locator("#correction-version").inner_text() == "0"
    row.locator("button.apply").click()
    page.wait_for_selector("#confirm[open]")
    page.click("#confirm-ok")
    page.wait_for_function("() => document.getElementById('correction-version')"
                           ".textContent === '1'", timeout=60_000)
    page.wait_for_selector(f"#runs tr[data-run='{run_id}'] >> text=applied as version 1")
    # the verification the apply measured after its write, in the run's row
    shown = page.locator(f"#runs tr[data-run='{run_id}'] .applied").inner_text()
    assert "verification measured after the write: max height error" in shown, shown
    assert "passed" in shown, shown
    applied = [float(r[2]) for r in rows]

    # roll back to the factory zeros: version 1 -> version 2, with version 0's values
    page.select_option("#rollback-version", "0")
    page.click("#rollback")
    page.wait_for_selector("#confirm[open]")
    what = page.locator("#confirm-what").inner_text()
    assert "version 1 becomes version 2" in what, what
    rows = _confirm_rows(page)
    assert [float(r[1]) for r in rows] == pytest.approx(applied, abs=1e-5)
    assert all(float(r[2]) == 0.0 for r in rows)
    page.screenshot(path=str(out / "status-page-rollback-confirm.png"), full_page=True)
    page.click("#confirm-ok")
    page.wait_for_function("() => document.getElementById('correction-version')"
                           ".textContent === '2'", timeout=60_000)
    assert "+0.00000" in page.locator("#correction-values").inner_text()
    # the history plot: offsets relative to the factory zero, its text readable as shown
    page.wait_for_function("() => { const i = document.querySelector('#history img');"
                           " return i && i.complete && i.naturalWidth > 0; }")
    shown = page.evaluate("() => { const i = document.querySelector('#history img');"
                          " return [i.clientWidth]; }")
    svg = httpx.get(base + "/api/v1/offsets/history.svg", headers=AUTH, timeout=60).text
    assert "offsets relative to the factory zero" in svg
    sizes = [float(v) for v in re.findall(r"font-size:\s*([0-9.]+)px", svg)]
    assert sizes, svg[:500]
    # the SVG's sizes are in its viewBox's units: as many px as the page shows it wide
    view_w = float(re.search(r'viewBox="0 0 ([0-9.]+) ', svg).group(1))  # type: ignore[union-attr]
    smallest = min(sizes) * shown[0] / view_w
    assert smallest >= 11.0, (min(sizes), shown, view_w)
    print(f"history plot: smallest text {smallest:.1f} px as shown ({shown[0]} px wide)")
    page.screenshot(path=str(out / "status-page-after-rollback.png"), full_page=True)
