"""The embedded mode's emulated cell in a thread with its own event loop
(uscald.service.embedded): the daemon's loop runs none of the emulators, the devices
answer through it, and no thread is left behind on shutdown or on a failed start."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest

import uscald.service.app as app_module
from uscald.calibration import DeviceEndpoints, close_devices, open_devices
from uscald.config import CellConfig
from uscald.devices.digitizer import GateConfig
from uscald.kinematics import RobotModel
from uscald.service.app import API, create_app
from uscald.service.embedded import THREAD_NAME, EmbeddedCell
from uscald.service.settings import ServiceSettings
from uscald.sim.cell import EmulatedCell


def cell_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == THREAD_NAME]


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
        "state": {"directory": str(tmp_path / "state")},
        "devices": {"mode": "embedded", "emulated": {"seed": seed}}})


@pytest.fixture(autouse=True)
def _no_state_directory_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("STATE_DIRECTORY", raising=False)


@pytest.mark.parametrize("seed", [0, 3])
async def test_the_daemon_reaches_the_cell_in_its_thread_and_closes_it(
        tmp_path: Path, seed: int) -> None:
    assert cell_threads() == []
    app = create_app(embedded_settings(tmp_path, seed))
    async with app.router.lifespan_context(app):
        threads = cell_threads()
        assert len(threads) == 1 and threads[0].is_alive()
        assert threads[0] is not threading.current_thread()
        # nothing of the emulated cell on the daemon's loop (it used to run all of it)
        assert emulator_tasks() == []
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app),
                                     base_url="http://t") as c:
            health = (await c.get(API + "/health")).json()
            assert health["status"] == "ok" and health["devices_ok"] is True
            # a request answered by the controller emulator in the other thread
            offsets = await c.get(API + "/offsets")
            assert offsets.status_code == 200 and offsets.json()["version"] == 0
    assert cell_threads() == []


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
    assert cell_threads() == []


def _unbindable(robot: RobotModel, cell: CellConfig) -> EmulatedCell:
    emu = EmulatedCell(robot, cell, 0, can_channel="uscald-test-unbindable")
    emu.controller.host = "256.0.0.1"  # no such address: the TCP server cannot start
    return emu


BUILDS: dict[str, tuple[Callable[[RobotModel, CellConfig], EmulatedCell], type,
                         str | None]] = {
    "building the world": (
        lambda r, c: EmulatedCell(r, c, 0, can_interface="socketcan"), ValueError,
        "can_interface 'socketcan'"),
    "starting the servers": (_unbindable, OSError, None),
}


@pytest.mark.parametrize("where", list(BUILDS))
async def test_a_cell_that_cannot_start_says_why_and_leaves_no_thread(
        robot: RobotModel, cell: CellConfig, where: str) -> None:
    build, error, message = BUILDS[where]
    emu = EmbeddedCell(lambda: build(robot, cell))
    with pytest.raises(error, match=message):
        await emu.start()
    assert not emu.alive and cell_threads() == []
    await emu.close()  # closing again: nothing left to do, no error


async def test_the_cells_own_devices_work_across_the_threads(
        robot: RobotModel, cell: CellConfig) -> None:
    """TCP, socket:// and python-can's virtual bus, from this loop to the cell's."""
    emu = EmbeddedCell(lambda: EmulatedCell(robot, cell, 0,
                                            can_channel="uscald-test-across-threads"))
    ends = await emu.start()
    try:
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
    assert cell_threads() == []
