"""The status page in a real headless browser (Debian's Chromium, driven by Playwright):
`uscald serve --config config/emulated.toml`, the token entered on the page, a run
started from the page and followed live to success, the run in the list, its report
opened, the offsets history drawn; screenshots kept in the test-artifact directory
($USCALD_TEST_ARTIFACTS, else test-artifacts/)."""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from service_daemon import ROOT, TOKEN, Daemon, artifacts_dir, free_port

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
                    "USCALD_CALIBRATION__FINE_POSES": "20"},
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

    page.click("#start")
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

    # forgetting the token empties the page
    page.click("#token-forget")
    assert page.locator("#devices tr").count() == 0
    assert page.evaluate("sessionStorage.getItem('uscald-api-token')") is None
    ctx.close()
    assert (out / "status-page.png").stat().st_size > 10_000
