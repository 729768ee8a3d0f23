"""The history in SQLite (WAL) in the state directory: runs, every observation as it is
taken, results, the zero checks with their observations, every offset write, the
corrections seen on the controller, and an audit log of the API calls that change
anything.

The corrections seen are keyed by the daemon's own id (`correction_log.id`), never by
the controller's version: a controller restarted without its saved data counts its
versions from 0 again, and a history keyed by them would have its records overwritten.
A record is added whenever what the controller holds changed, each marked good or not
(uscald.service.watch decides: a version going backwards, or values differing from the
history's for the same version, are not good).

All access goes through one dedicated thread (a single-worker executor), so the event
loop never waits on the disk and the writes keep their order: an observation submitted
before the next one is committed before it. Each write is its own transaction; in WAL
mode a committed transaction survives the process being killed.
"""

from __future__ import annotations

import asyncio
import json
import sqlite3
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any, TypeVar

SCHEMA_VERSION = 5
DB_NAME = "uscald.sqlite3"

T = TypeVar("T")

# The zero checks (uscald.check, schema 4): each check and its observations.
_CHECK_TABLES = """
CREATE TABLE checks (
    id TEXT PRIMARY KEY,
    seq INTEGER NOT NULL UNIQUE,
    state TEXT NOT NULL,
    requested_by TEXT,
    trigger TEXT NOT NULL,
    reference_run TEXT,
    created_at REAL NOT NULL,
    finished_at REAL,
    verdict TEXT,
    result TEXT,
    failure TEXT
);
CREATE TABLE check_observations (
    check_id TEXT NOT NULL REFERENCES checks(id),
    idx INTEGER NOT NULL,
    face INTEGER NOT NULL,
    joints_deg TEXT NOT NULL,
    water_path_mm REAL NOT NULL,
    water_path_sigma_mm REAL NOT NULL,
    amplitude_pct REAL NOT NULL,
    precision_deg REAL NOT NULL,
    moves INTEGER NOT NULL,
    pulses INTEGER NOT NULL,
    taken_at REAL NOT NULL,
    PRIMARY KEY (check_id, idx)
)
"""

_SCHEMA = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE runs (
    id TEXT PRIMARY KEY,
    seq INTEGER NOT NULL UNIQUE,
    state TEXT NOT NULL,
    phase TEXT,
    progress REAL NOT NULL DEFAULT 0,
    message TEXT,
    options TEXT NOT NULL,
    requested_by TEXT,
    created_at REAL NOT NULL,
    started_at REAL,
    finished_at REAL,
    result TEXT,
    failure TEXT,
    applied TEXT
);
CREATE TABLE observations (
    run_id TEXT NOT NULL REFERENCES runs(id),
    idx INTEGER NOT NULL,
    phase TEXT NOT NULL,
    face INTEGER NOT NULL,
    joints_deg TEXT NOT NULL,
    water_path_mm REAL NOT NULL,
    water_path_sigma_mm REAL NOT NULL,
    amplitude_pct REAL NOT NULL,
    precision_deg REAL NOT NULL,
    moves INTEGER NOT NULL,
    pulses INTEGER NOT NULL,
    taken_at REAL NOT NULL,
    acquired INTEGER,
    offset_from_prediction_deg REAL,
    amplitude_map TEXT,
    PRIMARY KEY (run_id, idx)
);
CREATE TABLE correction_log (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    version INTEGER NOT NULL,
    checksum INTEGER,
    values_deg TEXT NOT NULL,
    seen_at REAL NOT NULL,
    good INTEGER NOT NULL,
    note TEXT
);
CREATE TABLE offset_writes (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    at REAL NOT NULL,
    kind TEXT NOT NULL,
    run_id TEXT,
    before_version INTEGER NOT NULL,
    before_deg TEXT NOT NULL,
    after_version INTEGER,
    after_deg TEXT,
    ok INTEGER NOT NULL,
    who TEXT NOT NULL,
    why TEXT NOT NULL,
    verification TEXT
);
CREATE TABLE audit (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    at REAL NOT NULL,
    who TEXT NOT NULL,
    method TEXT NOT NULL,
    path TEXT NOT NULL,
    status INTEGER NOT NULL,
    detail TEXT
);
""" + _CHECK_TABLES

# From version N to N+1 (each its own transaction); a database newer than this daemon
# is refused. 2: the echo search's amplitude samples and whether it had to acquire, for
# the run's report. 3: the corrections seen keyed by the daemon's own id (the table
# keyed by the controller's version could be overwritten), the old ones kept as good.
# 4: the zero checks (uscald.check) and their observations. 5: an apply's measured
# verification with its write (both passes' heights, their maxima, passed or not, the
# version written and the one rolled back to).
_MIGRATIONS: dict[int, tuple[str, ...]] = {
    1: ("ALTER TABLE observations ADD COLUMN acquired INTEGER",
        "ALTER TABLE observations ADD COLUMN offset_from_prediction_deg REAL",
        "ALTER TABLE observations ADD COLUMN amplitude_map TEXT"),
    2: ("CREATE TABLE correction_log (id INTEGER PRIMARY KEY AUTOINCREMENT, "
        "version INTEGER NOT NULL, checksum INTEGER, values_deg TEXT NOT NULL, "
        "seen_at REAL NOT NULL, good INTEGER NOT NULL, note TEXT)",
        "INSERT INTO correction_log (version, checksum, values_deg, seen_at, good, note) "
        "SELECT version, NULL, values_deg, seen_at, 1, 'from schema 2' FROM corrections "
        "ORDER BY seen_at, version",
        "DROP TABLE corrections"),
    3: tuple(t for t in _CHECK_TABLES.split(";") if t.strip()),
    4: ("ALTER TABLE offset_writes ADD COLUMN verification TEXT",),
}
_LOG_COLUMNS = ("id", "version", "checksum", "values_deg", "seen_at", "good", "note")

_OBS_COLUMNS = ("idx", "phase", "face", "joints_deg", "water_path_mm", "water_path_sigma_mm",
                "amplitude_pct", "precision_deg", "moves", "pulses", "taken_at", "acquired",
                "offset_from_prediction_deg", "amplitude_map")
_OBS_KEYS = ("index", *_OBS_COLUMNS[1:])

_RUN_COLUMNS = ("id", "seq", "state", "phase", "progress", "message", "options",
                "requested_by", "created_at", "started_at", "finished_at", "result",
                "failure", "applied")
_JSON_COLUMNS = ("options", "result", "applied")
_CHECK_COLUMNS = ("id", "seq", "state", "requested_by", "trigger", "reference_run",
                  "created_at", "finished_at", "verdict", "result", "failure")
_CHECK_OBS_COLUMNS = ("idx", "face", "joints_deg", "water_path_mm", "water_path_sigma_mm",
                      "amplitude_pct", "precision_deg", "moves", "pulses", "taken_at")


APPLY_INTERRUPTED = ("the daemon stopped during the apply (crash or kill): the controller may "
                     "hold the correction unverified, not saved on it; check it (uscald "
                     "status) and roll back if so")


class StoreError(RuntimeError):
    pass


def _row_to_run(row: tuple[Any, ...]) -> dict[str, Any]:
    d = dict(zip(_RUN_COLUMNS, row, strict=True))
    for c in _JSON_COLUMNS:
        if d[c] is not None:
            d[c] = json.loads(d[c])
    return d


class Store:
    def __init__(self, directory: Path) -> None:
        self.path = directory / DB_NAME
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="uscald-store")
        self._db: sqlite3.Connection | None = None

    # ------------------------------------------------------------ plumbing
    async def _do(self, fn: Callable[..., T], *args: Any) -> T:
        return await asyncio.get_running_loop().run_in_executor(self._pool, fn, *args)

    def submit(self, fn: Callable[..., T], *args: Any) -> Future[T]:
        """Queue a write from synchronous code (the run's observation sink)."""
        return self._pool.submit(fn, *args)

    @property
    def db(self) -> sqlite3.Connection:
        if self._db is None:
            raise StoreError("store not open")
        return self._db

    def _open(self) -> list[str]:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        db.execute("PRAGMA journal_mode=WAL")
        db.execute("PRAGMA synchronous=NORMAL")
        db.execute("PRAGMA foreign_keys=ON")
        db.execute("PRAGMA busy_timeout=5000")
        self._db = db
        have = db.execute("SELECT name FROM sqlite_master WHERE name='meta'").fetchone()
        if have is None:
            with db:
                db.execute("BEGIN")
                for stmt in _SCHEMA.split(";"):
                    if stmt.strip():
                        db.execute(stmt)
                db.execute("INSERT INTO meta VALUES ('schema_version', ?)",
                           (str(SCHEMA_VERSION),))
        version = self.schema_version()
        while version in _MIGRATIONS and version < SCHEMA_VERSION:
            with db:
                db.execute("BEGIN")
                for stmt in _MIGRATIONS[version]:
                    db.execute(stmt)
                version += 1
                db.execute("UPDATE meta SET value=? WHERE key='schema_version'",
                           (str(version),))
        if version != SCHEMA_VERSION:
            raise StoreError(f"{self.path}: schema version {version}, this daemon knows "
                             f"version {SCHEMA_VERSION}")
        # A run left queued or running was cut short (a crash, kill -9, power loss).
        cut = [r[0] for r in db.execute(
            "SELECT id FROM runs WHERE state IN ('queued', 'running')")]
        if cut:
            with db:
                db.execute("BEGIN")
                db.executemany(
                    "UPDATE runs SET state='interrupted', finished_at=?, failure=? WHERE id=?",
                    [(time.time(), "the daemon stopped during the run (crash or kill); "
                      "its observations are kept", i) for i in cut])
        with db:
            db.execute("UPDATE checks SET state='interrupted', finished_at=?, failure=? WHERE "
                       "state IN ('queued', 'running')",
                       (time.time(), "the daemon stopped during the check (crash or kill)"))
        # An apply left running (its verification cut short): said in the run's record.
        for run_id, applied in db.execute(
                "SELECT id, applied FROM runs WHERE applied LIKE '%\"state\": \"running\"%'"
                ).fetchall():
            a = json.loads(applied)
            if a.get("state") == "running":
                a.update(state="interrupted", failed=APPLY_INTERRUPTED, finished_at=time.time())
                with db:
                    db.execute("UPDATE runs SET applied=? WHERE id=?", (json.dumps(a), run_id))
        return cut

    @classmethod
    def read_only(cls, directory: Path) -> Store:
        """The history opened for reading only, beside a running daemon (nothing marked
        interrupted, no schema created or migrated): call `_get_run`, `_observations`, ...
        directly (blocking), then `close_read_only`. Raises StoreError when there is no
        history there or its schema is not this daemon's."""
        s = cls(directory)
        if not s.path.is_file():
            raise StoreError(f"{s.path}: no history there (is it the daemon's state "
                             "directory?)")
        s._db = sqlite3.connect(f"{s.path.resolve().as_uri()}?mode=ro", uri=True,
                                check_same_thread=False)
        try:
            version = s.schema_version()
        except sqlite3.Error as exc:
            s.close_read_only()
            raise StoreError(f"{s.path}: not a uscald history: {exc}") from None
        if version != SCHEMA_VERSION:
            s.close_read_only()
            raise StoreError(f"{s.path}: schema version {version}, this uscald reads version "
                             f"{SCHEMA_VERSION} (the daemon migrates it when it starts)")
        return s

    def close_read_only(self) -> None:
        self._close()
        self._pool.shutdown(wait=False)

    async def open(self) -> list[str]:
        """Create or check the schema; returns the runs marked interrupted."""
        return await self._do(self._open)

    def _close(self) -> None:
        if self._db is not None:
            self._db.close()
            self._db = None

    async def close(self) -> None:
        await self._do(self._close)
        self._pool.shutdown(wait=True)

    def schema_version(self) -> int:
        return int(self.db.execute(
            "SELECT value FROM meta WHERE key='schema_version'").fetchone()[0])

    # ------------------------------------------------------------ runs
    def _insert_run(self, run: dict[str, Any]) -> int:
        with self.db:
            self.db.execute("BEGIN")
            seq = self.db.execute("SELECT COALESCE(MAX(seq), 0) + 1 FROM runs").fetchone()[0]
            self.db.execute(
                "INSERT INTO runs (id, seq, state, phase, progress, message, options, "
                "requested_by, created_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (run["id"], seq, run["state"], run.get("phase"), run.get("progress", 0.0),
                 run.get("message"), json.dumps(run["options"]), run.get("requested_by"),
                 run["created_at"]))
        return int(seq)

    async def insert_run(self, run: dict[str, Any]) -> int:
        return await self._do(self._insert_run, run)

    def _update_run(self, run_id: str, fields: dict[str, Any]) -> None:
        cols = [c for c in fields if c in _RUN_COLUMNS and c not in ("id", "seq")]
        vals = [json.dumps(fields[c]) if c in _JSON_COLUMNS and fields[c] is not None
                else fields[c] for c in cols]
        with self.db:
            self.db.execute(f"UPDATE runs SET {', '.join(f'{c}=?' for c in cols)} WHERE id=?",
                            (*vals, run_id))

    async def update_run(self, run_id: str, **fields: Any) -> None:
        await self._do(self._update_run, run_id, fields)

    def _get_run(self, run_id: str) -> dict[str, Any] | None:
        row = self.db.execute(f"SELECT {', '.join(_RUN_COLUMNS)} FROM runs WHERE id=?",
                              (run_id,)).fetchone()
        if row is None:
            return None
        d = _row_to_run(row)
        d["observations"] = self.db.execute(
            "SELECT COUNT(*) FROM observations WHERE run_id=?", (run_id,)).fetchone()[0]
        return d

    async def get_run(self, run_id: str) -> dict[str, Any] | None:
        return await self._do(self._get_run, run_id)

    def _list_runs(self, limit: int) -> list[dict[str, Any]]:
        rows = self.db.execute(
            f"SELECT {', '.join(_RUN_COLUMNS)} FROM runs ORDER BY seq DESC LIMIT ?", (limit,))
        out = [_row_to_run(r) for r in rows]
        counts = dict(self.db.execute(
            "SELECT run_id, COUNT(*) FROM observations GROUP BY run_id").fetchall())
        for d in out:
            d["observations"] = counts.get(d["id"], 0)
        return out

    async def list_runs(self, limit: int = 100) -> list[dict[str, Any]]:
        return await self._do(self._list_runs, limit)

    # ------------------------------------------------------------ observations
    def add_observation(self, run_id: str, obs: dict[str, Any]) -> None:
        """Blocking: call on the store's thread (through `submit`)."""
        amap = obs.get("amplitude_map")
        acquired = obs.get("acquired")
        with self.db:
            self.db.execute(
                f"INSERT INTO observations (run_id, {', '.join(_OBS_COLUMNS)}) "
                f"VALUES ({', '.join('?' * (1 + len(_OBS_COLUMNS)))})",
                (run_id, obs["index"], obs["phase"], obs["face"], json.dumps(obs["joints_deg"]),
                 obs["water_path_mm"], obs["water_path_sigma_mm"], obs["amplitude_pct"],
                 obs["precision_deg"], obs["moves"], obs["pulses"], obs["taken_at"],
                 None if acquired is None else int(bool(acquired)),
                 obs.get("offset_from_prediction_deg"),
                 None if amap is None else json.dumps(amap)))

    def _observations(self, run_id: str) -> list[dict[str, Any]]:
        """Every observation of the run in order; `amplitude_map` is the echo search's
        samples [[tilt_x_deg, tilt_y_deg, amplitude_pct], ...] (None before schema 2)."""
        rows = self.db.execute(
            f"SELECT {', '.join(_OBS_COLUMNS)} FROM observations WHERE run_id=? ORDER BY idx",
            (run_id,))
        out = []
        for r in rows:
            d = dict(zip(_OBS_KEYS, r, strict=True))
            d["joints_deg"] = json.loads(d["joints_deg"])
            if d["amplitude_map"] is not None:
                d["amplitude_map"] = json.loads(d["amplitude_map"])
            if d["acquired"] is not None:
                d["acquired"] = bool(d["acquired"])
            out.append(d)
        return out

    async def observations(self, run_id: str) -> list[dict[str, Any]]:
        return await self._do(self._observations, run_id)

    # ------------------------------------------------------------ corrections
    def _saw_correction(self, version: int, values: list[float], checksum: int | None = None,
                        good: bool = True, note: str | None = None) -> int | None:
        """Record what the controller holds, unless the last record says the same
        (version, checksum, values, good); returns the new record's id, or None."""
        last = self._last_correction(good_only=False)
        if (last is not None and last["version"] == version and last["good"] == good
                and last["values_deg"] == list(values)
                and (checksum is None or last["checksum"] in (None, checksum))):
            return None
        with self.db:
            cur = self.db.execute(
                "INSERT INTO correction_log (version, checksum, values_deg, seen_at, good, "
                "note) VALUES (?, ?, ?, ?, ?, ?)",
                (version, checksum, json.dumps(list(values)), time.time(), int(good), note))
        return cur.lastrowid

    async def saw_correction(self, version: int, values: list[float],
                             checksum: int | None = None, good: bool = True,
                             note: str | None = None) -> int | None:
        return await self._do(self._saw_correction, version, values, checksum, good, note)

    def _log_row(self, row: tuple[Any, ...]) -> dict[str, Any]:
        d = dict(zip(_LOG_COLUMNS, row, strict=True))
        d["values_deg"] = list(json.loads(d["values_deg"]))
        d["good"] = bool(d["good"])
        return d

    def _last_correction(self, good_only: bool = True) -> dict[str, Any] | None:
        row = self.db.execute(
            f"SELECT {', '.join(_LOG_COLUMNS)} FROM correction_log "
            f"{'WHERE good=1 ' if good_only else ''}ORDER BY id DESC LIMIT 1").fetchone()
        return None if row is None else self._log_row(row)

    async def last_good_correction(self) -> dict[str, Any] | None:
        """The last correction recorded as good (the one `restore` writes back)."""
        return await self._do(self._last_correction, True)

    def _correction(self, version: int) -> list[float] | None:
        """The values last recorded as good for the controller's `version`."""
        row = self.db.execute("SELECT values_deg FROM correction_log WHERE version=? AND "
                              "good=1 ORDER BY id DESC LIMIT 1", (version,)).fetchone()
        return None if row is None else list(json.loads(row[0]))

    async def correction(self, version: int) -> list[float] | None:
        return await self._do(self._correction, version)

    def _corrections(self) -> list[dict[str, Any]]:
        """Every record in order of the daemon's id (a version may appear more than once:
        a controller restarted at version 0 counts again)."""
        return [self._log_row(r) for r in self.db.execute(
            f"SELECT {', '.join(_LOG_COLUMNS)} FROM correction_log ORDER BY id")]

    async def corrections(self) -> list[dict[str, Any]]:
        return await self._do(self._corrections)

    def _offset_write(self, w: dict[str, Any]) -> None:
        ver = w.get("verification")
        with self.db:
            self.db.execute(
                "INSERT INTO offset_writes (at, kind, run_id, before_version, before_deg, "
                "after_version, after_deg, ok, who, why, verification) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (time.time(), w["kind"], w.get("run_id"), w["before_version"],
                 json.dumps(w["before_deg"]), w.get("after_version"),
                 None if w.get("after_deg") is None else json.dumps(w["after_deg"]),
                 int(bool(w["ok"])), w["who"], w["why"],
                 None if ver is None else json.dumps(ver)))

    async def offset_write(self, **w: Any) -> None:
        await self._do(self._offset_write, w)

    def _offset_writes(self) -> list[dict[str, Any]]:
        """Every write in order; an apply's `verification` is what it measured after
        writing (None for the other kinds, and for an apply before schema 5)."""
        keys = ("id", "at", "kind", "run_id", "before_version", "before_deg",
                "after_version", "after_deg", "ok", "who", "why", "verification")
        out = []
        for r in self.db.execute(f"SELECT {', '.join(keys)} FROM offset_writes ORDER BY id"):
            d = dict(zip(keys, r, strict=True))
            for k in ("before_deg", "after_deg", "verification"):
                d[k] = None if d[k] is None else json.loads(d[k])
            d["ok"] = bool(d["ok"])
            out.append(d)
        return out

    async def offset_writes(self) -> list[dict[str, Any]]:
        return await self._do(self._offset_writes)

    # ------------------------------------------------------------ zero checks
    def _insert_check(self, check: dict[str, Any]) -> int:
        with self.db:
            self.db.execute("BEGIN")
            seq = self.db.execute("SELECT COALESCE(MAX(seq), 0) + 1 FROM checks").fetchone()[0]
            self.db.execute(
                "INSERT INTO checks (id, seq, state, requested_by, trigger, reference_run, "
                "created_at) VALUES (?, ?, ?, ?, ?, ?, ?)",
                (check["id"], seq, check["state"], check.get("requested_by"), check["trigger"],
                 check.get("reference_run"), check["created_at"]))
        return int(seq)

    async def insert_check(self, check: dict[str, Any]) -> int:
        return await self._do(self._insert_check, check)

    def _update_check(self, check_id: str, fields: dict[str, Any]) -> None:
        cols = [c for c in fields if c in _CHECK_COLUMNS and c not in ("id", "seq")]
        vals = [json.dumps(fields[c]) if c == "result" and fields[c] is not None
                else fields[c] for c in cols]
        with self.db:
            self.db.execute(f"UPDATE checks SET {', '.join(f'{c}=?' for c in cols)} "
                            "WHERE id=?", (*vals, check_id))

    async def update_check(self, check_id: str, **fields: Any) -> None:
        await self._do(self._update_check, check_id, fields)

    def _check_row(self, row: tuple[Any, ...]) -> dict[str, Any]:
        d = dict(zip(_CHECK_COLUMNS, row, strict=True))
        if d["result"] is not None:
            d["result"] = json.loads(d["result"])
        d["observations"] = self.db.execute(
            "SELECT COUNT(*) FROM check_observations WHERE check_id=?", (d["id"],)).fetchone()[0]
        return d

    def _get_check(self, check_id: str) -> dict[str, Any] | None:
        row = self.db.execute(f"SELECT {', '.join(_CHECK_COLUMNS)} FROM checks WHERE id=?",
                              (check_id,)).fetchone()
        return None if row is None else self._check_row(row)

    async def get_check(self, check_id: str) -> dict[str, Any] | None:
        return await self._do(self._get_check, check_id)

    def _list_checks(self, limit: int) -> list[dict[str, Any]]:
        rows = self.db.execute(f"SELECT {', '.join(_CHECK_COLUMNS)} FROM checks ORDER BY seq "
                               "DESC LIMIT ?", (limit,)).fetchall()
        return [self._check_row(r) for r in rows]

    async def list_checks(self, limit: int = 100) -> list[dict[str, Any]]:
        return await self._do(self._list_checks, limit)

    def add_check_observation(self, check_id: str, obs: dict[str, Any]) -> None:
        """Blocking: call on the store's thread (through `submit`)."""
        with self.db:
            self.db.execute(
                f"INSERT INTO check_observations (check_id, {', '.join(_CHECK_OBS_COLUMNS)}) "
                f"VALUES ({', '.join('?' * (1 + len(_CHECK_OBS_COLUMNS)))})",
                (check_id, obs["index"], obs["face"], json.dumps(obs["joints_deg"]),
                 *(obs[k] for k in _CHECK_OBS_COLUMNS[3:])))

    def _check_observations(self, check_id: str) -> list[dict[str, Any]]:
        rows = self.db.execute(f"SELECT {', '.join(_CHECK_OBS_COLUMNS)} FROM check_observations "
                               "WHERE check_id=? ORDER BY idx", (check_id,))
        out = []
        for r in rows:
            d = dict(zip(("index", *_CHECK_OBS_COLUMNS[1:]), r, strict=True))
            d["joints_deg"] = json.loads(d["joints_deg"])
            out.append(d)
        return out

    async def check_observations(self, check_id: str) -> list[dict[str, Any]]:
        return await self._do(self._check_observations, check_id)

    def _last_succeeded_run(self) -> dict[str, Any] | None:
        row = self.db.execute(f"SELECT {', '.join(_RUN_COLUMNS)} FROM runs WHERE "
                              "state='succeeded' ORDER BY seq DESC LIMIT 1").fetchone()
        return None if row is None else _row_to_run(row)

    async def last_succeeded_run(self) -> dict[str, Any] | None:
        """The last calibration that succeeded (a zero check's reference)."""
        return await self._do(self._last_succeeded_run)

    # ------------------------------------------------------------ audit
    def _audit(self, who: str, method: str, path: str, status: int, detail: str | None) -> None:
        with self.db:
            self.db.execute(
                "INSERT INTO audit (at, who, method, path, status, detail) "
                "VALUES (?, ?, ?, ?, ?, ?)", (time.time(), who, method, path, status, detail))

    async def audit(self, who: str, method: str, path: str, status: int,
                    detail: str | None = None) -> None:
        await self._do(self._audit, who, method, path, status, detail)

    def _audit_log(self) -> list[dict[str, Any]]:
        keys = ("id", "at", "who", "method", "path", "status", "detail")
        return [dict(zip(keys, r, strict=True)) for r in self.db.execute(
            f"SELECT {', '.join(keys)} FROM audit ORDER BY id")]

    async def audit_log(self) -> list[dict[str, Any]]:
        return await self._do(self._audit_log)
