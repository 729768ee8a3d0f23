"""Logs for journald: one line per record, `<priority>` prefix when standard error is
the journal (JOURNAL_STREAM, which systemd sets), the run id on every line."""

from __future__ import annotations

import logging
import os
import sys

_PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3,
             logging.CRITICAL: 2}


class _RunFilter(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        from uscald.service.runner import current_run

        if not hasattr(record, "run_id"):
            record.run_id = current_run.get()
        record.priority = _PRIORITY.get(record.levelno, 6)
        return True


def setup_logging(level: int = logging.INFO) -> None:
    journal = bool(os.environ.get("JOURNAL_STREAM"))
    fmt = ("<%(priority)d>" if journal else "%(asctime)s ") + (
        "%(levelname)s %(name)s run=%(run_id)s: %(message)s")
    h = logging.StreamHandler(sys.stderr)
    h.setFormatter(logging.Formatter(fmt))
    h.addFilter(_RunFilter())
    root = logging.getLogger()
    root.handlers[:] = [h]
    root.setLevel(level)
