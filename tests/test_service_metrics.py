"""GET /metrics: Prometheus text that prometheus_client's own parser reads; a registry
per app; through the real daemon, the run, device and offset figures follow a run and
an apply."""

from __future__ import annotations

import time
from pathlib import Path

import httpx
from conftest import MOVING, arm_moving
from prometheus_client.parser import text_string_to_metric_families
from service_daemon import (
    API,
    AUTH,
    SHORT_RUN,
    Daemon,
    apply_run,
    events,
    free_port,
    write_config,
)

from uscald.service.app import create_app
from uscald.service.settings import ServiceSettings

Samples = dict[tuple[str, tuple[tuple[str, str], ...]], float]


def samples(text: str) -> Samples:
    out: Samples = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def value(s: Samples, name: str, **labels: str) -> float | None:
    return s.get((name, tuple(sorted(labels.items()))))


async def test_each_app_has_its_own_registry(tmp_path: Path) -> None:
    apps = [create_app(ServiceSettings.model_validate(
        {"state": {"directory": str(tmp_path / str(i))}})) for i in range(2)]
    got = []
    for i, app in enumerate(apps):
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app),
                                     base_url="http://127.0.0.1") as c:
            for _ in range(3 * i):
                assert (await c.get(API + "/health")).status_code == 200
            r = await c.get("/metrics")
            assert r.status_code == 200
            assert r.headers["content-type"].startswith("text/plain")
            got.append(samples(r.text))
    name = "uscald_http_requests_total"
    assert value(got[0], name, method="GET", route="/api/v1/health", status="200") is None
    assert value(got[1], name, method="GET", route="/api/v1/health", status="200") == 3.0
    assert value(got[0], "uscald_build_info", version="0.1.0") == 1.0
    # not started (no lifespan): no made-up device or run figures
    assert not any(k[0].startswith(("uscald_device", "uscald_calibration")) for k in got[1])


async def test_the_loop_s_tasks_are_counted(tmp_path: Path) -> None:
    """uscald_asyncio_tasks follows the loop's tasks (the soak's leak figure)."""
    import asyncio

    app = create_app(ServiceSettings.model_validate(
        {"state": {"directory": str(tmp_path)}}))
    async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app),
                                 base_url="http://127.0.0.1") as c:
        async def tasks() -> float | None:
            return value(samples((await c.get("/metrics")).text), "uscald_asyncio_tasks")

        before = await tasks()
        assert before is not None and before >= 1  # this test's own task at least
        hold = asyncio.Event()
        extra = [asyncio.create_task(hold.wait()) for _ in range(5)]
        assert await tasks() == before + 5
        hold.set()
        await asyncio.gather(*extra)
        assert await tasks() == before


def test_metrics_follow_a_run_and_an_apply(tmp_path: Path, daemons: list[Daemon]) -> None:
    port = free_port()
    d = Daemon(write_config(tmp_path / "m.toml", tmp_path / "state", port,
                            fine_poses=SHORT_RUN), port)
    daemons.append(d)
    d.wait_ready()

    def scrape() -> Samples:
        r = httpx.get(d.base + "/metrics", timeout=10.0)  # open, like /health
        assert r.status_code == 200
        return samples(r.text)

    s0 = scrape()
    assert value(s0, "uscald_calibrations_total", state="succeeded") == 0.0
    assert value(s0, "uscald_calibration_running") == 0.0
    for dev in ("controller", "pulser", "digitizer"):
        assert value(s0, "uscald_device_up", device=dev) == 1.0
    assert value(s0, "uscald_offsets_version") == 0.0
    ok0 = value(s0, "uscald_watchdog_last_ok_timestamp_seconds")
    assert ok0 is not None and ok0 <= time.time()

    c = httpx.Client(base_url=d.base + API, headers=AUTH, timeout=60.0)
    run_id = c.post("/calibrations", json={}).json()["id"]
    # during the run: running, its phase named with its id, progress between 0 and 1
    seen = events(d.base, run_id, until=arm_moving)
    assert seen[-1][0] == "progress", seen  # the run going, not ended
    mid = scrape()
    assert value(mid, "uscald_calibration_running") == 1.0
    phases = [dict(k[1]) for k in mid if k[0] == "uscald_calibration_phase_info"]
    assert len(phases) == 1 and phases[0]["run_id"] == run_id
    assert phases[0]["phase"] in MOVING
    assert 0.0 < (value(mid, "uscald_calibration_progress_ratio") or 0.0) < 1.0

    end = events(d.base, run_id)[-1][1]
    assert end["state"] == "succeeded", end["failure"]
    s1 = scrape()
    assert value(s1, "uscald_calibrations_total", state="succeeded") == 1.0
    assert value(s1, "uscald_calibrations_total", state="failed") == 0.0
    assert value(s1, "uscald_calibration_running") == 0.0
    assert not [k for k in s1 if k[0] == "uscald_calibration_phase_info"]
    t_end = value(s1, "uscald_calibration_last_end_timestamp_seconds", state="succeeded")
    assert t_end is not None and end["finished_at"] <= t_end <= time.time()
    assert value(s1, "uscald_http_requests_total", method="POST",
                 route="/api/v1/calibrations", status="202") == 1.0
    assert (value(s1, "uscald_http_request_duration_seconds_count",
                  route="/api/v1/calibrations/{run_id}/events") or 0) >= 2
    # the run's own id never becomes a label of the HTTP figures
    assert not any(run_id in v for k in s1 for _, v in k[1]
                   if k[0].startswith("uscald_http"))

    applied = apply_run(d.base, run_id, "metrics test")[-1][1]["applied"]
    assert applied["state"] == "succeeded", applied
    s2 = scrape()
    assert value(s2, "uscald_offsets_version") == 1.0
    for j, off in end["result"]["correction_offsets_deg"].items():  # as written
        assert value(s2, "uscald_offsets_correction_degrees", joint=j) == off
    # the watchdog's link check goes on
    deadline = time.monotonic() + 15.0
    while (value(scrape(), "uscald_watchdog_last_ok_timestamp_seconds") or 0) <= ok0:
        assert time.monotonic() < deadline, "no link check passed in 15 s"
        time.sleep(0.5)
