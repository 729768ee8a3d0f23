"""The SQLite history: schema versioned, observations kept as taken, a run cut short
marked interrupted at the next open; and the safe write-back against a controller that
does not hold what was written."""

from __future__ import annotations

import sqlite3
import time
from pathlib import Path
from typing import Any

import pytest

from uscald.calibration import CellDevices
from uscald.config import CellConfig
from uscald.devices.controller import Correction, CorrectionWrite
from uscald.errors import CorrectionVerifyError
from uscald.kinematics import RobotModel
from uscald.service.runner import ConflictError, Runner, WriteBackError
from uscald.service.settings import ServiceSettings
from uscald.service.store import SCHEMA_VERSION, Store, StoreError


def _obs(i: int) -> dict[str, Any]:
    return {"index": i, "phase": "coarse", "face": i % 3, "joints_deg": [float(i)] * 6,
            "water_path_mm": 60.0 + i, "water_path_sigma_mm": 0.01, "amplitude_pct": 55.0,
            "precision_deg": 0.01, "moves": 3, "pulses": 40, "taken_at": time.time()}


async def test_a_run_cut_short_is_interrupted_with_its_observations(tmp_path: Path) -> None:
    s = Store(tmp_path)
    assert await s.open() == []
    await s.insert_run({"id": "r1", "state": "running", "options": {}, "created_at": 1.0})
    await s.insert_run({"id": "r0", "state": "succeeded", "options": {}, "created_at": 0.5})
    for i in range(5):
        s.submit(s.add_observation, "r1", _obs(i))
    await s.close()  # as after a kill: the row still says running

    db = sqlite3.connect(tmp_path / "uscald.sqlite3")
    assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    db.close()
    s = Store(tmp_path)
    assert await s.open() == ["r1"]
    run = await s.get_run("r1")
    assert run is not None and run["state"] == "interrupted" and run["observations"] == 5
    assert (await s.get_run("r0"))["state"] == "succeeded"  # type: ignore[index]
    obs = await s.observations("r1")
    assert [o["index"] for o in obs] == list(range(5)) and obs[3]["joints_deg"] == [3.0] * 6
    assert await s.open() == []  # once only
    await s.close()


async def test_schema_is_versioned(tmp_path: Path) -> None:
    s = Store(tmp_path)
    await s.open()
    assert await s._do(s.schema_version) == SCHEMA_VERSION
    await s.close()
    db = sqlite3.connect(tmp_path / "uscald.sqlite3")
    db.execute("UPDATE meta SET value='99' WHERE key='schema_version'")
    db.commit()
    db.close()
    with pytest.raises(StoreError, match="schema version 99"):
        await Store(tmp_path).open()


class _Controller:
    """Holds versions like the VAL3 application; `skew` is added to what it stores."""

    def __init__(self, skew: float = 0.0, verify: bool = True) -> None:
        self.versions: list[tuple[float, ...]] = [(0.0,) * 6]
        self.skew = skew
        self.verify = verify
        self.persisted = 0

    def _c(self) -> Correction:
        v = self.versions[-1]
        return Correction(len(self.versions) - 1, 0, self.persisted, v, v)

    async def persist_correction(self) -> Correction:
        self.persisted = len(self.versions) - 1
        return self._c()

    async def read_correction(self) -> Correction:
        return self._c()

    async def write_correction(self, values: Any) -> CorrectionWrite:
        before = self._c()
        v = tuple(float(x) for x in values)
        self.versions.append(tuple(x + self.skew for x in v))
        if self.verify and self.versions[-1] != v:  # as the real client checks
            raise CorrectionVerifyError(f"read back {self.versions[-1]}, wrote {v}")
        return CorrectionWrite(before, self._c())

    async def rollback_correction(self, to_version: int | None = None) -> Correction:
        assert to_version is not None
        self.versions.append(self.versions[to_version])
        return self._c()

    async def stop(self) -> None:
        pass


async def _runner(tmp_path: Path, ctl: _Controller, robot: RobotModel, cell: CellConfig,
                  offsets: list[float]) -> tuple[Runner, str]:
    store = Store(tmp_path)
    await store.open()
    dev = CellDevices(ctl, None, None)  # type: ignore[arg-type]
    runner = Runner(ServiceSettings(), robot, cell, dev, store)
    await store.insert_run({"id": "ok", "state": "succeeded", "options": {},
                            "created_at": 1.0})
    names = ("J1", "J2", "J3", "J4", "J5", "J6")
    await store.update_run("ok", result={
        "offsets_deg": dict(zip(names, offsets, strict=True)),
        "offset_sigma_deg": dict.fromkeys(names, 0.001),
        "correction_before": {"version": 0, "values_deg": [0.0] * 6}})
    return runner, "ok"


@pytest.mark.parametrize("verify", [True, False], ids=["client-detects", "readback-detects"])
async def test_a_write_that_does_not_read_back_is_restored_and_fails(
        tmp_path: Path, robot: RobotModel, cell: CellConfig, verify: bool) -> None:
    """(An apply's write is the calibration's own, read back by the controller client:
    tests/test_calibration.py; restore and rollback write through `_write_verified`.)"""
    ctl = _Controller(skew=1e-3, verify=verify)
    runner, _ = await _runner(tmp_path, ctl, robot, cell, [0.1, -0.2, 0.3, 0.0, 0.1, 0.2])
    good = [0.1, -0.2, 0.3, 0.0, 0.1, 0.2]
    await runner.store.saw_correction(4, good)  # the history's last good correction
    with pytest.raises(WriteBackError, match=r"previous correction \(version 0\) restored "
                       r"as version 2"):
        await runner.restore("test", "fault")
    assert ctl.versions[-1] == (0.0,) * 6  # the previous values hold again
    writes = await runner.store.offset_writes()
    assert len(writes) == 1 and writes[0]["ok"] is False and "FAILED" in writes[0]["why"]
    assert writes[0]["kind"] == "restore" and writes[0]["verification"] is None
    await runner.store.close()


async def test_an_apply_is_refused_before_anything_moves(tmp_path: Path, robot: RobotModel,
                                                         cell: CellConfig) -> None:
    ctl = _Controller()
    runner, run_id = await _runner(tmp_path, ctl, robot, cell, [0.1, -3.0, 0.3, 0.0, 0.1, 0.2])
    with pytest.raises(ConflictError, match=r"J2 offset -3\.0000 deg beyond \+-1"):
        await runner.apply(run_id, "auto", "auto", auto=True)
    assert len(ctl.versions) == 1  # nothing written
    # the controller moved on: a run measured on top of version 0 is stale now
    await ctl.write_correction([0.0] * 5 + [0.5])
    with pytest.raises(ConflictError, match="measured on top of version 0"):
        await runner.apply(run_id, "test", "by hand")
    assert runner.active is None and len(ctl.versions) == 2  # the slot free, no write
    assert await runner.store.offset_writes() == []
    await runner.store.close()


async def test_schema_4_migrates_and_an_apply_cut_short_is_said_at_the_next_open(
        tmp_path: Path) -> None:
    s = Store(tmp_path)
    await s.open()
    await s.insert_run({"id": "r1", "state": "succeeded", "options": {}, "created_at": 1.0})
    await s.update_run("r1", applied={"state": "running", "by": "test", "at": 2.0})
    await s.close()
    # as a schema 4 history left it: no verification with the writes
    db = sqlite3.connect(tmp_path / "uscald.sqlite3")
    db.execute("ALTER TABLE offset_writes DROP COLUMN verification")
    db.execute("INSERT INTO offset_writes (at, kind, run_id, before_version, before_deg, "
               "after_version, after_deg, ok, who, why) VALUES (1, 'apply', 'r0', 0, '[0]', "
               "1, '[1]', 1, 'old', 'before schema 5')")
    db.execute("UPDATE meta SET value='4' WHERE key='schema_version'")
    db.commit()
    db.close()
    s = Store(tmp_path)
    await s.open()
    assert await s._do(s.schema_version) == SCHEMA_VERSION == 5
    ver = {"measured": True, "height_error_mm": [0.01, None], "passed": False}
    await s.offset_write(kind="apply", run_id="r1", before_version=1, before_deg=[1.0],
                         after_version=2, after_deg=[2.0], ok=False, who="t", why="w",
                         verification=ver)
    old, new = await s.offset_writes()
    assert old["why"] == "before schema 5" and old["verification"] is None
    assert new["verification"] == ver
    # the daemon stopped during r1's apply: its record says so (the controller to check)
    applied = (await s.get_run("r1"))["applied"]  # type: ignore[index]
    assert applied["state"] == "interrupted" and "check it" in applied["failed"], applied
    await s.close()
