"""The daemon's worker process (uscald.service.children.Worker), to which the procedure
hands its CPU-heavy calls (uscald.offload): they run in another process, it ends with
the daemon (closed, or the daemon killed), a dead one is replaced, the procedure's
errors cross it intact; and the daemon itself loads neither scipy nor the emulators
(its idle memory: benchmarks/service_load.py)."""

from __future__ import annotations

import os
import pickle
import signal
import subprocess
import sys
import textwrap
import time
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import pytest
from service_daemon import ROOT, TOKEN

from uscald.calibration import CalibrationFailedError, Phase
from uscald.identification.observations import GrossError, UnobservableError
from uscald.service.children import Worker


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"  # a zombie is dead (its parent has not reaped it yet)


def gone_within(pid: int, seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while alive(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    return not alive(pid)


def raise_gross() -> None:
    raise GrossError("observation 3 fits face 1", observation=3, kind="mislabelled face",
                     variance_factor=9.5, limit=1.8, fits_face=1)


async def test_a_call_runs_in_a_process_of_its_own_named_niced_and_closed() -> None:
    w = Worker("uscald-test", niceness=7)
    try:
        pid = await w.run(os.getpid)
        assert pid != os.getpid()
        assert Path(f"/proc/{pid}/comm").read_text().strip() == "uscald-test"
        nice = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[16])
        assert nice >= 7 or nice == os.nice(0)  # (a filter refusing setpriority: the same)
        assert await w.run(os.getpid) == pid  # one process, kept
    finally:
        w.close()
    assert gone_within(pid, 30.0)


async def test_a_worker_killed_fails_its_call_and_the_next_gets_a_new_one() -> None:
    w = Worker("uscald-test")
    try:
        pid = await w.run(os.getpid)
        os.kill(pid, signal.SIGKILL)
        with pytest.raises(BrokenProcessPool):
            await w.run(time.sleep, 0.2)
        again = await w.run(os.getpid)
        assert again not in (pid, os.getpid())
    finally:
        w.close()


async def test_the_procedures_errors_cross_with_their_fields() -> None:
    # an error of its own __init__ that did not unpickle broke the whole pool
    for exc in (CalibrationFailedError(Phase.PREFLIGHT, "face +z is out of reach"),
                UnobservableError("J1 and J6 cannot be told apart", ["J1", "J6"])):
        back = pickle.loads(pickle.dumps(exc))
        assert type(back) is type(exc) and str(back) == str(exc)
        assert back.__dict__ == exc.__dict__
    w = Worker("uscald-test")
    try:
        with pytest.raises(GrossError) as err:
            await w.run(raise_gross)
        e = err.value
        assert (e.observation, e.kind, e.variance_factor, e.limit, e.fits_face) == (
            3, "mislabelled face", 9.5, 1.8, 1)
        assert str(e) == "observation 3 fits face 1"
        assert await w.run(os.getpid) != os.getpid()  # the pool still works
    finally:
        w.close()


def test_the_worker_dies_with_its_daemon_killed_without_a_word() -> None:
    script = textwrap.dedent("""
        import asyncio, os, sys
        from uscald.service.children import Worker

        async def main():
            w = Worker("uscald-test")
            print(await w.run(os.getpid), flush=True)
            await asyncio.sleep(120)

        asyncio.run(main())
    """)
    p = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True,
                         cwd=ROOT)
    try:
        assert p.stdout is not None
        pid = int(p.stdout.readline())
        assert alive(pid)
        p.kill()
        p.wait(10)
        assert gone_within(pid, 10.0), f"worker {pid} left after kill -9 of its parent"
    finally:
        if p.poll() is None:
            p.kill()


def test_the_daemon_loads_neither_scipy_nor_the_emulators(tmp_path: Path) -> None:
    # The daemon started (the embedded cell in its child) and asked once; what it has
    # imported then is its idle memory: scipy (~75 MB) and the emulators belong to its
    # worker and the cell's process.
    script = textwrap.dedent(f"""
        import asyncio, sys
        import httpx
        import uscald.service.daemon
        from uscald.service.app import API, create_app
        from uscald.service.settings import ServiceSettings

        async def main():
            app = create_app(ServiceSettings.model_validate({{
                "server": {{"token": "{TOKEN}"}},
                "state": {{"directory": {str(tmp_path / "state")!r}}},
                "devices": {{"mode": "embedded"}}}}))
            async with app.router.lifespan_context(app):
                async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app),
                                             base_url="http://127.0.0.1") as c:
                    assert (await c.get(API + "/health")).json()["devices_ok"] is True

        asyncio.run(main())
        print(sorted({{m for m in sys.modules
                      if m.split(".")[0] in ("scipy", "matplotlib")
                      or m.startswith("uscald.sim.")}}))
    """)
    env = {k: v for k, v in os.environ.items() if k != "STATE_DIRECTORY"}
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         cwd=ROOT, env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "[]"
