"""The embedded mode's emulated cell in a child process with its own event loop
(uscald.service.embedded): the daemon's loop runs none of the emulators, the devices
answer through it, and no process is left behind on shutdown, on a failed start, or
when the daemon is killed."""

from __future__ import annotations

import asyncio
import contextlib
import functools
import multiprocessing
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

import can
import httpx
import pytest
from service_daemon import AUTH, TOKEN, Daemon, free_port, write_config

import uscald.service.app as app_module
from uscald.calibration import DeviceEndpoints, close_devices, open_devices
from uscald.config import CellConfig
from uscald.devices.digitizer import GateConfig
from uscald.kinematics import RobotModel
from uscald.service.app import API, create_app
from uscald.service.embedded import PROCESS_NAME, THREAD_NAME, CellProcess, EmbeddedCell
from uscald.service.settings import ServiceSettings
from uscald.sim.cell import EmulatedCell


def cells() -> list[Any]:
    """This process's embedded cells (multiprocessing reaps the ended ones here)."""
    return [p for p in multiprocessing.active_children() if p.name == PROCESS_NAME]


def children_of(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError):
            if int(stat.read_text().rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(stat.parent.name))
    return out


def emulator_tasks() -> list[str]:
    """The tasks of this loop whose coroutine is an emulator's (uscald.sim)."""
    names = []
    for t in asyncio.all_tasks():
        code = getattr(t.get_coro(), "cr_code", None)
        if code is not None and "/uscald/sim/" in code.co_filename:
            names.append(code.co_qualname)
    return names


def embedded_settings(tmp_path: Path, seed: int) -> ServiceSettings:
    return ServiceSettings.model_validate({
        "server": {"token": TOKEN},
        "state": {"directory": str(tmp_path / "state")},
        "devices": {"mode": "embedded", "emulated": {"seed": seed}}})


@pytest.fixture(autouse=True)
def _no_state_directory_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("STATE_DIRECTORY", raising=False)


@pytest.mark.parametrize("seed", [0, 3])
async def test_the_daemon_reaches_the_cell_in_its_thread_and_closes_it(
        tmp_path: Path, seed: int) -> None:
    assert cells() == []
    app = create_app(embedded_settings(tmp_path, seed))
    async with app.router.lifespan_context(app):
        children = cells()
        assert len(children) == 1 and children[0].is_alive()
        # nothing of the emulated cell on the daemon's loop (it used to run all of it)
        assert emulator_tasks() == []
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app),
                                     base_url="http://127.0.0.1") as c:
            health = (await c.get(API + "/health")).json()
            assert health["status"] == "ok" and health["devices_ok"] is True
            # a request answered by the controller emulator in the other thread
            offsets = await c.get(API + "/offsets", headers=AUTH)
            assert offsets.status_code == 200 and offsets.json()["version"] == 0
    assert cells() == []


async def test_a_start_that_fails_after_the_cell_started_closes_it(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    async def refuse(*_a: Any) -> None:
        raise OSError("digitizer: no such bus")

    monkeypatch.setattr(app_module, "open_devices", refuse)
    app = create_app(embedded_settings(tmp_path, 0))
    with pytest.raises(OSError, match="no such bus"):
        async with app.router.lifespan_context(app):
            pass
    assert app.state.startup_error == "digitizer: no such bus"
    assert cells() == []


def _unbindable(robot: RobotModel, cell: CellConfig, **can_args: Any) -> EmulatedCell:
    emu = EmulatedCell(robot, cell, 0, **can_args)
    emu.controller.host = "256.0.0.1"  # no such address: the TCP server cannot start
    return emu


def _no_multicast(robot: RobotModel, cell: CellConfig, **can_args: Any) -> EmulatedCell:
    """As on a machine with only a loopback interface up: no multicast route."""
    if can_args["can_interface"] == "udp_multicast":
        raise can.CanInitializationError("could not create or configure socket")
    return EmulatedCell(robot, cell, 0, **can_args)


def threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == THREAD_NAME]


async def test_a_cell_whose_world_cannot_be_built_says_why_and_leaves_no_process(
        robot: RobotModel, cell: CellConfig) -> None:
    host = CellProcess(functools.partial(EmulatedCell, robot, cell, 0,
                                         can_interface="socketcan"))
    with pytest.raises(ValueError, match="can_interface 'socketcan'"):
        await host.start()
    assert not host.alive and cells() == []
    await host.close()  # closing again: nothing left to do, no error


async def test_a_cell_whose_servers_cannot_start_says_why_and_leaves_nothing(
        robot: RobotModel, cell: CellConfig) -> None:
    emu = EmbeddedCell(functools.partial(_unbindable, robot, cell))
    with pytest.raises(OSError):
        await emu.start()
    assert not emu.alive and cells() == [] and threads() == []
    await emu.close()


async def test_without_multicast_the_cell_runs_in_a_thread_on_a_virtual_bus(
        robot: RobotModel, cell: CellConfig, caplog: pytest.LogCaptureFixture) -> None:
    emu = EmbeddedCell(functools.partial(_no_multicast, robot, cell))
    ends = await emu.start()
    try:
        assert emu.hosted_in == "thread" and ends.can_interface == "virtual"
        assert cells() == [] and len(threads()) == 1
        assert "cannot be udp_multicast here" in caplog.text
        assert emulator_tasks() == []  # its own loop, not this one
        devices = await open_devices(robot, DeviceEndpoints.of(ends.as_dict()))
        try:
            assert (await devices.controller.read_correction()).version == 0
        finally:
            await close_devices(devices)
    finally:
        await emu.close()
    assert threads() == [] and not emu.alive


async def test_the_cells_own_devices_work_across_the_processes(
        robot: RobotModel, cell: CellConfig) -> None:
    """TCP, socket:// and python-can's udp_multicast bus, to the cell's process."""
    emu = EmbeddedCell(functools.partial(EmulatedCell, robot, cell, 0))
    ends = await emu.start()
    try:
        assert emu.hosted_in == "process" and ends.can_interface == "udp_multicast"
        devices = await open_devices(robot, DeviceEndpoints.of(ends.as_dict()))
        try:
            correction = await devices.controller.read_correction()
            assert correction.version == 0
            assert float(await devices.pulser.query("WT")) > 0.0  # water temperature
            await devices.digitizer.configure_gate(GateConfig(20_000.0, 190_000.0, 10.0, 1))
            burst = await devices.digitizer.acquire(4)
            assert (len(burst.results), burst.missing, burst.repeated) == (4, 0, 0)
        finally:
            await close_devices(devices)
    finally:
        await emu.close()
    assert cells() == []


def running(pid: int) -> bool:
    try:  # a zombie has ended (its new parent reaps it)
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_the_cell_ends_when_the_daemon_is_killed(tmp_path: Path) -> None:
    """kill -9: no shutdown at all; the child reads end-of-file on its pipe and ends."""
    port = free_port()
    d = Daemon(write_config(tmp_path / "serve.toml", tmp_path / "state", port), port)
    children: list[int] = []
    try:
        d.wait_ready()
        # the cell, the report's renderer (started with the daemon) and multiprocessing's
        # resource tracker: all must end
        children = children_of(d.p.pid)
        names = [Path(f"/proc/{c}/comm").read_text().strip() for c in children]
        assert names.count("uscald-cell") == 1, names
        d.p.kill()
        d.p.wait(10)
        # (the renderer, killed while it imports, ends once its imports are done: on this
        # shared machine, tens of seconds)
        deadline = time.monotonic() + 60.0
        while any(map(running, children)) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(map(running, children)), f"left behind: {children}"
    finally:
        d.stop()
        for c in filter(running, children):
            os.kill(c, signal.SIGKILL)
