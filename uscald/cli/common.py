"""What every command of the `uscald` command line shares: the exit codes, the parser that
raises instead of exiting, the argument types, and the `Command` entry of the table."""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn

from uscald.config import ConfigError
from uscald.kinematics import CONTROLLER_CORRECTION_LIMIT_DEG

if TYPE_CHECKING:
    from tqdm import tqdm

EXIT_USAGE = 2
EXIT_RUN_FAILED = 10
EXIT_RUN_CANCELLED = 11  # cancelled or interrupted
EXIT_CONFLICT = 12  # 409
EXIT_UNAUTHORIZED = 13  # 401
EXIT_REFUSED = 14  # any other error status from the daemon
EXIT_UNREACHABLE = 15
# The controller's correction limit (RunChecks.max_correction_deg's ceiling): an emulated
# offset beyond it could not be corrected, and one of 1000 deg is one of -80.
MAX_OFFSET_DEG = CONTROLLER_CORRECTION_LIMIT_DEG


class UsageError(Exception):
    pass


class Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{self.prog}: {message}")


@dataclass(frozen=True)
class Command:
    """One line of the command table: `uscald NAME` with its help, its arguments and the
    function that runs it (returning the exit code). `daemon`: it talks to a running
    daemon, so it takes --url, --token, --config and --json and its client errors map to
    the exit codes 12..15."""

    name: str
    help: str
    description: str
    arguments: Callable[[Parser], None]
    run: Callable[[argparse.Namespace], int]
    daemon: bool = False


def no_arguments(p: Parser) -> None:
    """For a command that takes none beyond the common ones."""


def _no_underscore(text: str, what: str) -> None:
    # Python's float() and int() read "1_0" as 10; on a command line it is a typo.
    if "_" in text:
        raise argparse.ArgumentTypeError(f"{text!r} is not {what}")


def joint_value(text: str) -> float:
    _no_underscore(text, "a number")
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return v


def seed(text: str) -> int:
    _no_underscore(text, "a whole number")
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"{v} must be 0 or more")
    return v


def can_node(text: str) -> int:
    _no_underscore(text, "a node number")
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a node number") from None
    if not 1 <= v <= 8:
        raise argparse.ArgumentTypeError(f"{v} is not a digitizer node (1..8)")
    return v


def port(text: str) -> int:
    _no_underscore(text, "a port number")
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"{v} is not a port number (0..65535)")
    return v


def offsets(text: str) -> tuple[float, ...]:
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 6:
        raise argparse.ArgumentTypeError(
            f"needs 6 comma-separated values (J1..J6, deg), got {len(parts)}: {text!r}"
        )
    values = tuple(joint_value(p) for p in parts)
    for j, v in enumerate(values):
        if abs(v) > MAX_OFFSET_DEG:
            raise argparse.ArgumentTypeError(
                f"J{j + 1} = {v:g} deg is beyond the controller's correction limit of "
                f"+-{MAX_OFFSET_DEG:g} deg"
            )
    return values


def version(text: str) -> int:
    _no_underscore(text, "a version number")
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a version number") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"{v} must be 0 or more")
    return v


def limit(text: str) -> int:
    _no_underscore(text, "a whole number")
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if not 1 <= v <= 1000:
        raise argparse.ArgumentTypeError(f"{v} is not in 1..1000")
    return v


def check_writable(name: str, option: str) -> Path:
    """Fail before a run, not after it, when its output cannot be written."""
    path = Path(name)
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise ConfigError(f"{option} {name}: is a directory")
    if not parent.is_dir():
        raise ConfigError(f"{option} {name}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise ConfigError(f"{option} {name}: not writable")
    return path


@contextlib.contextmanager
def ctrl_c_raises() -> Iterator[None]:
    """Inside, Ctrl-C (SIGINT) raises KeyboardInterrupt however the command was started: a
    shell without job control starts a background command (`uscald calibrate ... &` in a
    script, a test runner started so) with SIGINT ignored, which Python then keeps, and
    the operator's Ctrl-C would not cancel the run. The handler before is put back after
    (the CLI called in-process, by a test); outside the main thread, nothing to do."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        if before is not None:  # (None: a handler set outside Python, not restorable)
            signal.signal(signal.SIGINT, before)


def progress_bar() -> tqdm[NoReturn]:
    """The progress on standard error: a bar where it is a terminal, disabled elsewhere
    (the caller then prints a line per phase)."""
    from tqdm import tqdm

    return tqdm(total=1000, file=sys.stderr, unit="", leave=False, disable=None,
                bar_format="{desc:<34.34}|{bar}| {percentage:3.0f}% [{elapsed}]")
