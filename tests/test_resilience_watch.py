"""The controller's correction watched (uscald.service.watch): a controller restarted
without its saved data comes back at version 0; the next link check raises the alarm
(health degraded with the reason, the Prometheus gauge), applying is refused, and
restore writes the history's last good values back, read back and recorded. The
history is keyed by the daemon's own id: the version counted again does not overwrite
the record of the first version 1."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pytest

from uscald.calibration import DeviceEndpoints, close_devices, open_devices
from uscald.config import CellConfig
from uscald.devices.controller import Correction
from uscald.kinematics import RobotModel
from uscald.service.metrics import Metrics
from uscald.service.runner import ConflictError, Runner
from uscald.service.settings import ServiceSettings
from uscald.service.store import SCHEMA_VERSION, Store
from uscald.sim.cell import EmulatedCell
from uscald.sim.controller import ControllerEmulator

VALUES = [0.012, -0.034, 0.021, 0.0, -0.015, 0.008]


async def _restart_without_data(emu: EmulatedCell, ports: tuple[int, int]) -> None:
    """The controller powered off and on with its saved data gone: version 0, zeros."""
    await emu.controller.close()
    emu.controller = ControllerEmulator(emu.world)
    await emu.controller.start(*ports)


async def test_a_controller_back_at_version_0_raises_the_alarm_and_restore_writes_back(
        tmp_path: Path, robot: RobotModel, cell: CellConfig) -> None:
    emu = EmulatedCell(robot, cell, 3, noise="none")
    ends = await emu.start()
    devices = await open_devices(robot, DeviceEndpoints.of(ends.as_dict()))
    store = Store(tmp_path)
    await store.open()
    runner = Runner(ServiceSettings(), robot, cell, devices, store)
    metrics = Metrics(lambda: runner)
    try:
        assert await runner.check_links() and runner.watch.alarm is None
        before = await runner.read_correction()
        written = await runner._write_verified(before, VALUES, kind="apply", run_id=None,
                                               who="test", why="a correction to lose")
        assert written.version == 1
        assert await runner.check_links() and runner.watch.alarm is None
        assert b"uscald_correction_alarm 0.0" in metrics.exposition()

        await _restart_without_data(emu, (ends.motion_port, ends.state_port))
        ok = await runner.check_links()
        if not ok:  # the first request finds the old link gone; the next reconnects
            ok = await runner.check_links()
        assert ok
        alarm = runner.watch.alarm
        assert alarm is not None and "went back to version 0" in alarm, alarm
        assert str(VALUES) in alarm
        assert b"uscald_correction_alarm 1.0" in metrics.exposition()
        # a run measured on the zeros is not applied on top of them
        await store.insert_run({"id": "r", "state": "succeeded", "options": {},
                                "created_at": 1.0})
        names = ("J1", "J2", "J3", "J4", "J5", "J6")
        await store.update_run("r", result={
            "offsets_deg": dict.fromkeys(names, 0.001),
            "offset_sigma_deg": dict.fromkeys(names, 0.0001),
            "correction_before": {"version": 0, "values_deg": [0.0] * 6}})
        with pytest.raises(ConflictError, match="not applied: the controller's correction "
                           "went back") as e:
            await runner.apply("r", "test", "on top of the zeros")
        assert e.value.context["state"] == "correction_alarm"
        assert emu.controller.version == 0  # nothing written

        after = await runner.restore("test", "the controller lost its data")
        assert isinstance(after, Correction)
        assert np.allclose(after.values_deg, VALUES, atol=1e-12)
        assert after.version == 1 and after.persisted_version == 1  # read back, saved
        held = np.array(emu.controller.correction)  # the controller's convention
        assert np.allclose(robot.convention.delta_to_model(held), VALUES, atol=1e-12)
        assert runner.watch.alarm is None
        assert await runner.check_links() and runner.watch.alarm is None
        assert b"uscald_correction_alarm 0.0" in metrics.exposition()

        writes = await store.offset_writes()
        assert [w["kind"] for w in writes] == ["apply", "restore"] and writes[-1]["ok"]
        assert writes[-1]["before_version"] == 0
        assert writes[-1]["after_deg"] == list(after.values_deg)
        # both version 1 records kept (the first write's and the restore's), the zeros
        # seen at version 0 after the restart recorded as not good
        log = await store.corrections()
        ones = [r for r in log if r["version"] == 1]
        assert len(ones) == 2 and all(r["good"] for r in ones)
        bad = [r for r in log if not r["good"]]
        assert len(bad) == 1 and bad[0]["version"] == 0 and bad[0]["values_deg"] == [0.0] * 6
        assert len({r["id"] for r in log}) == len(log)
    finally:
        await close_devices(devices)
        await store.close()
        await emu.close()


async def test_the_same_version_with_other_values_is_an_alarm(tmp_path: Path) -> None:
    from uscald.service.watch import CorrectionWatch

    store = Store(tmp_path)
    await store.open()
    w = CorrectionWatch(store)
    c1 = Correction(4, 0x1234, 4, tuple(VALUES), tuple(VALUES))
    assert await w.observe(c1) is None and await w.observe(c1) is None
    assert len(await store.corrections()) == 1  # the same twice: one record
    other = Correction(4, 0x1234, 4, (0.0,) * 6, (0.0,) * 6)
    assert "version 4 holds" in (await w.observe(other) or "")
    crc = Correction(4, 0x9999, 4, tuple(VALUES), tuple(VALUES))
    assert "checksum 00009999" in (await w.observe(crc) or "")
    assert await w.observe(c1) is None and w.alarm is None  # back as recorded
    later = Correction(5, 0x55, 4, (0.1,) * 6, (0.1,) * 6)  # written at the controller
    assert await w.observe(later) is None and w.good is not None and w.good["version"] == 5
    await store.close()


async def test_schema_2_corrections_are_kept_in_the_new_history(tmp_path: Path) -> None:
    s = Store(tmp_path)
    await s.open()
    await s.close()
    db = sqlite3.connect(tmp_path / "uscald.sqlite3")
    db.execute("DROP TABLE correction_log")
    for later in ("check_observations", "checks"):  # (schema 4's)
        db.execute(f"DROP TABLE {later}")
    db.execute("ALTER TABLE offset_writes DROP COLUMN verification")  # (schema 5's)
    db.execute("CREATE TABLE corrections (version INTEGER PRIMARY KEY, values_deg TEXT NOT "
               "NULL, seen_at REAL NOT NULL)")
    db.execute("INSERT INTO corrections VALUES (0, '[0,0,0,0,0,0]', 1.0), "
               "(1, '[0.1,0,0,0,0,0]', 2.0)")
    db.execute("UPDATE meta SET value='2' WHERE key='schema_version'")
    db.commit()
    db.close()
    s = Store(tmp_path)
    await s.open()
    assert await s._do(s.schema_version) == SCHEMA_VERSION
    assert [(r["version"], r["good"]) for r in await s.corrections()] == [(0, True), (1, True)]
    assert await s.correction(1) == [0.1, 0, 0, 0, 0, 0]
    await s.close()


def test_the_retries_are_in_the_metrics(tmp_path: Path, robot: RobotModel,
                                        cell: CellConfig) -> None:
    from uscald.calibration import CellDevices
    from uscald.devices.retry import RetryCounters

    class _Dev:
        def __init__(self) -> None:
            self.retries = RetryCounters()

    ctl, dig = _Dev(), _Dev()
    dig.retries.retries["gate configuration"] = 2
    ctl.retries.gave_up["GET_STATUS"] = 1
    store = Store(tmp_path)
    runner = Runner(ServiceSettings(), robot, cell,
                    CellDevices(ctl, None, dig), store)  # type: ignore[arg-type]
    text = Metrics(lambda: runner).exposition().decode()
    assert ('uscald_device_retries_total{device="digitizer",request="gate configuration"} '
            '2.0') in text
    assert ('uscald_device_retries_exhausted_total{device="controller",request="GET_STATUS"} '
            '1.0') in text
