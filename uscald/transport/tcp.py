"""TCP transport: open a stream with a timeout, retry with capped exponential back-off."""

from __future__ import annotations

import asyncio
from dataclasses import dataclass


@dataclass(frozen=True)
class Backoff:
    initial_s: float = 0.05
    max_s: float = 2.0
    factor: float = 2.0

    def delays(self) -> list[float]:
        out, d = [], self.initial_s
        while d < self.max_s:
            out.append(d)
            d *= self.factor
        return out


async def open_stream(
    host: str, port: int, timeout_s: float
) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
    """One attempt; raises ConnectionError (with the endpoint) or TimeoutError."""
    try:
        return await asyncio.wait_for(asyncio.open_connection(host, port), timeout_s)
    except TimeoutError:
        raise TimeoutError(f"{host}:{port}: no connection within {timeout_s} s") from None
    except OSError as exc:
        raise ConnectionError(f"{host}:{port}: {exc.strerror or exc}") from None


async def open_with_retry(
    host: str, port: int, timeout_s: float, window_s: float, backoff: Backoff = Backoff()
) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
    """Retry until `window_s` has passed; the delays grow to backoff.max_s and stay there."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + window_s
    delays = backoff.delays()
    attempt = 0
    while True:
        try:
            return await open_stream(host, port, timeout_s)
        except (ConnectionError, TimeoutError):
            delay = delays[attempt] if attempt < len(delays) else backoff.max_s
            attempt += 1
            if loop.time() + delay > deadline:
                raise
            await asyncio.sleep(delay)
