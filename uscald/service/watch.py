"""The controller's correction watched against the history: every read of it (each link
check, each apply, rollback or restore) compared with the last record the history holds
as good.

- the daemon's own verified write (apply, rollback, restore): the new good record;
- the same version, the same values and checksum: nothing to say;
- a later version (written at the controller, by its pendant or another client): said
  in the log and recorded as good (the controller's versions only count forward);
- an earlier version (a controller restarted without its saved data comes back at
  version 0, all zeros), or the same version with other values or another checksum:
  the ALARM. Health says "degraded" with the reason, /metrics' uscald_correction_alarm
  is 1, the status page shows it; what was seen is recorded as not good; applying a run
  is refused until `restore` wrote the last good values back (or the controller holds
  them again by itself);
- a correction neither the version an apply cut short (the daemon killed during it)
  started from, nor its values, nor saved on the controller: that apply's write, never
  verified: the ALARM too, until the start has rolled it back (`Runner.recover_applies`).
  Saved on the controller, it is the apply's own, saved once its verification passed."""

from __future__ import annotations

import logging
import math
from typing import Any

from uscald.devices.controller import Correction
from uscald.service.store import Store

log = logging.getLogger("uscald.service.watch")

_SAME_DEG = 1e-9  # the values travel as decimal text: equal to well below a micro-degree


def same_values(a: list[float], b: tuple[float, ...] | list[float]) -> bool:
    return len(a) == len(b) and all(math.isclose(x, y, rel_tol=0.0, abs_tol=_SAME_DEG)
                                    for x, y in zip(a, b, strict=True))


class CorrectionWatch:
    def __init__(self, store: Store) -> None:
        self.store = store
        self.good: dict[str, Any] | None = None  # the history's last good record
        self.alarm: str | None = None
        self.alarms = 0  # raised in this process (a counter for /metrics)
        self._loaded = False
        # run id -> the version its apply started from and its values, for the applies
        # cut short at the last stop that the start has not judged yet
        self.cut_short: dict[str, tuple[int, list[float]]] = {}

    def unverified(self, c: Correction) -> str | None:
        """The run whose apply, cut short, left `c` on the controller unverified: not the
        version it started from, not its values, not saved on the controller."""
        for run_id, (version, values) in self.cut_short.items():
            if (c.version != version and c.persisted_version != c.version
                    and not same_values(values, c.values_deg)):
                return run_id
        return None

    async def observe(self, c: Correction, *, written: bool = False) -> str | None:
        """Compare what the controller holds with the history and record it; returns the
        alarm's reason (None: consistent). `written`: the daemon's own write, verified
        by read-back."""
        if not self._loaded:
            self.good = await self.store.last_good_correction()
            self._loaded = True
        crc = c.checksum & 0xFFFFFFFF
        reason = None if written else self._judge(c, crc)
        if reason is None:
            if (self.good is not None and c.version > self.good["version"] and not written
                    and not self.cut_short):  # (else: the apply cut short, saved it)
                log.warning("the controller holds correction version %d %s, written "
                            "outside this daemon (the history's last was version %d)",
                            c.version, list(c.values_deg), self.good["version"])
            if self.alarm is not None:
                log.warning("correction alarm cleared: the controller holds version %d %s",
                            c.version, list(c.values_deg))
            self.alarm = None
            await self.store.saw_correction(c.version, list(c.values_deg), crc, True,
                                            "written by the daemon" if written else None)
            self.good = {"version": c.version, "checksum": crc,
                         "values_deg": list(c.values_deg)}
            return None
        if reason != self.alarm:
            self.alarms += 1
            log.error("CORRECTION ALARM: %s", reason)
        self.alarm = reason
        await self.store.saw_correction(c.version, list(c.values_deg), crc, False, reason)
        return reason

    def _judge(self, c: Correction, crc: int) -> str | None:
        run_id = self.unverified(c)
        if run_id is not None:
            v = self.cut_short[run_id][0]
            return (f"the controller holds correction version {c.version} "
                    f"{list(c.values_deg)}, not saved on it (persisted version "
                    f"{c.persisted_version}): the write of run {run_id}'s apply, never "
                    "verified (the daemon stopped during it: crash or kill); its start "
                    f"was version {v}: `uscald rollback {v}` puts its values back")
        g = self.good
        if g is None:
            return None  # nothing recorded yet: the first sight is the baseline
        last = f"the history's last good record is version {g['version']} {g['values_deg']}"
        fix = "; `uscald restore` writes those values back"
        if c.version < g["version"]:
            return (f"the controller's correction went back to version {c.version} "
                    f"{list(c.values_deg)} ({last}): a controller restarted without its "
                    f"saved data?{fix}")
        if c.version == g["version"] and (
                not same_values(g["values_deg"], c.values_deg)
                or (g["checksum"] is not None and g["checksum"] != crc)):
            return (f"the controller's correction version {c.version} holds "
                    f"{list(c.values_deg)} (checksum {crc:08x}), not what the history "
                    f"recorded for it ({last}){fix}")
        return None
