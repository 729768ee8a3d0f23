"""Typed async client of the pulser-receiver (drivers/pulser/COMMANDS.md) over pyserial.

Why a thread and not pyserial-asyncio(-fast): the port is any pyserial URL, and the
asyncio wrappers drive the port through its file descriptor, which the URL handlers
(socket://, rfc2217://, loop://) do not all offer. The traffic is a few short
request/reply lines per calibration, so one worker thread per port, blocking in
pyserial with pyserial's own read timeout, costs nothing and keeps every URL working.
All access to the port goes through that one thread, in order; the thread lives from
open() to close(), which waits for it.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TypeVar

import serial

from uscald.errors import DeviceError
from uscald.protocols.pulser_ascii import (
    MAX_LINE,
    SETTINGS,
    PulserReplyError,
    Setting,
    parse_ack,
    parse_query_reply,
)

log = logging.getLogger("uscald.devices.pulser")
T = TypeVar("T")


class PulserError(DeviceError):
    """The pulser-receiver failed, refused or answered nonsense."""


class PulserTimeoutError(PulserError, TimeoutError):
    pass


class PulserLinkError(PulserError):
    """The link is down or was lost (a cable, a socket:// gone): the next call reopens the
    port; a run waits for it to come back (uscald.devices.retry.link_lost)."""


class PulserVerifyError(PulserError):
    """A setting read back differs from what was written."""


def _identity(reply: str) -> None:
    if not reply.startswith("ID "):
        raise PulserReplyError(f"identity reply {reply!r} is not 'ID ...'")


_ER_TEXT = {1: "unknown mnemonic", 2: "value not allowed", 3: "syntax"}


@dataclass(frozen=True)
class PulserSettings:
    url: str
    baudrate: int = 9600
    timeout_s: float = 0.5


class PulserReceiver:
    def __init__(self, settings: PulserSettings) -> None:
        self.settings = settings
        self._port: serial.Serial | None = None
        self._pool: ThreadPoolExecutor | None = None
        self.bad_replies = 0
        self.reopens = 0
        self._opened = False

    @property
    def where(self) -> str:
        return f"pulser-receiver {self.settings.url}"

    async def open(self) -> str:
        """Open the port and return the identity line."""
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="pulser")
        await self._run(self._open_blocking)
        self._opened = True
        ident = await self.transact("ID?", _identity)
        return ident[3:]

    async def close(self) -> None:
        self._opened = False
        pool, self._pool = self._pool, None
        if pool is None:
            return
        # Queued behind a call in progress (at most its timeout), then the thread ends:
        # both waited for, off the loop.
        await asyncio.get_running_loop().run_in_executor(pool, self._close_blocking)
        await asyncio.to_thread(pool.shutdown, True)

    def _open_blocking(self) -> None:
        try:
            self._port = serial.serial_for_url(
                self.settings.url, baudrate=self.settings.baudrate,
                timeout=self.settings.timeout_s, write_timeout=self.settings.timeout_s,
            )
        except serial.SerialException as exc:
            raise PulserLinkError(f"{self.where}: cannot open: {exc}") from None
        except ValueError as exc:  # the URL itself
            raise PulserError(f"{self.where}: cannot open: {exc}") from None

    def _close_blocking(self) -> None:
        if self._port is not None:
            self._port.close()
            self._port = None

    async def _run(self, fn: Callable[..., T], *args: object) -> T:
        if self._pool is None:
            raise PulserError(f"{self.where}: not open")
        return await asyncio.get_running_loop().run_in_executor(self._pool, fn, *args)

    def _transact_blocking(self, line: str) -> str:
        if self._port is None:
            if not self._opened:
                raise PulserError(f"{self.where}: not open")
            self._open_blocking()  # the link was lost: reopen it (a cable, a socket://)
            self.reopens += 1
        port = self._port
        assert port is not None  # _open_blocking raises rather than leave it None
        if len(line) > MAX_LINE:
            raise PulserError(f"{self.where}: command {line!r} longer than {MAX_LINE} characters")
        try:
            port.reset_input_buffer()  # a late reply to an earlier line is not ours
            port.write(line.encode("ascii") + b"\r")
            raw: bytes = port.read_until(b"\r", size=4 * MAX_LINE)
        except (serial.SerialException, OSError) as exc:
            self._close_blocking()  # reopened by the next call
            raise PulserLinkError(f"{self.where}: {line!r}: link lost: {exc}") from None
        if not raw.endswith(b"\r"):
            raise PulserTimeoutError(
                f"{self.where}: no reply to {line!r} within {self.settings.timeout_s} s"
                + (f" (got {raw!r})" if raw else ""))
        try:
            return raw[:-1].decode("ascii").lstrip("\n")
        except UnicodeDecodeError:
            raise PulserReplyError(f"reply {raw!r} to {line!r} is not ASCII") from None

    async def transact(self, line: str, check: Callable[[str], object] | None = None) -> str:
        """One command, one reply line. A reply that `check` rejects (PulserReplyError) is
        counted and the line sent again once (every command of the set is idempotent)."""
        for attempt in (1, 2):
            try:
                reply: str = await self._run(self._transact_blocking, line)
                if check is not None:
                    check(reply)
                return reply
            except PulserReplyError as exc:
                self.bad_replies += 1
                log.warning("%s: %s (attempt %d)", self.where, exc, attempt)
                if attempt == 2:
                    raise PulserError(f"{self.where}: {exc}") from None
            except PulserTimeoutError:
                if attempt == 2:
                    raise
        raise AssertionError("unreachable")

    async def query(self, mnemonic: str) -> str:
        self._known(mnemonic)
        reply = await self.transact(f"{mnemonic}?", lambda r: parse_query_reply(mnemonic, r))
        return parse_query_reply(mnemonic, reply)

    async def set(self, mnemonic: str, value: str | float | int) -> str:
        """Write a setting and verify it by query; returns the value as the device holds it."""
        setting = self._known(mnemonic)
        try:
            want = setting.parse_value(str(value))
        except ValueError as exc:
            raise PulserError(f"{self.where}: {exc}") from None
        code = parse_ack(await self.transact(f"{mnemonic} {want}", parse_ack))
        if code:
            raise PulserError(f"{self.where}: {mnemonic} {want} refused: ER {code} "
                              f"({_ER_TEXT[code]})")
        got = await self.query(mnemonic)
        if got != want:
            raise PulserVerifyError(f"{self.where}: {setting.name} ({mnemonic}) written "
                                    f"{want}, read back {got}")
        return got

    async def configure(self, values: dict[str, str | float | int]) -> dict[str, str]:
        return {mn: await self.set(mn, v) for mn, v in values.items()}

    def _known(self, mnemonic: str) -> Setting:
        s = SETTINGS.get(mnemonic)
        if s is None:
            raise PulserError(f"{self.where}: setting {mnemonic!r}: not one of "
                              f"{', '.join(SETTINGS)}")
        return s
