"""The digitizer client's reader under a saturated 1 Mbit/s bus.

A classic CAN frame with 8 data bytes and an 11-bit id is about 125 bits on the wire
with stuffing, so a saturated 1 Mbit/s bus carries about 8,000 frames per second. A
sender thread puts GateResult frames with consecutive pulse counters on a python-can
virtual bus at that rate for `--seconds`; the real `Digitizer` client reads them as one
burst of `acquire` (Notifier thread, its listener called on the event loop, decode, the
burst's window). Printed: frames sent and received, frames missing, and the
reader's CPU use (process CPU time less the sender thread's own, over wall time).
Repeated `--runs` times; medians printed.

`--reader all` runs, alternately, the client as it is (a listener the Notifier calls on
the loop), the same client reading through python-can's AsyncBufferedReader and a task,
and the same client with the hand-off uscald had before (a listener batching frames into
the loop every 2 ms, one call_soon_threadsafe per batch), for side-by-side figures.

`--bursts N` measures instead what the calibration procedure does: N bursts of
`--count` (8) pulses, each answered at once by a minimal responder thread (ACQUIRE ->
`count` GateResults): the median and 95th percentile of a burst's wall time, and the
process CPU time per burst.

Usage: python benchmarks/can_reader.py [--rate 8000] [--seconds 5] [--runs 3]
                                       [--reader client|async|batched|all]
       python benchmarks/can_reader.py --bursts 1000 [--count 8] [--reader all]
"""

from __future__ import annotations

import argparse
import asyncio
import threading
import time
from collections import deque

import can
import numpy as np

from uscald.devices.digitizer import Digitizer, DigitizerSettings
from uscald.protocols.digitizer_can import Command, Control, GateResult, GateStatus, frame_id

SESSION = 1  # the client's (the frames of another session it drops: DIGITIZER.md)


def sender(channel: str, rate: float, seconds: float, out: dict[str, float]) -> None:
    bus = can.Bus(interface="virtual", channel=channel)
    gid = frame_id("GateResult")
    n_total = int(rate * seconds)
    # only the frames sent (encoding all 65536 took longer than the watchdog on a loaded
    # machine)
    frames = [GateResult(i & 0xFFFF, 55.0, 81_000.0 + i % 100, GateStatus.ECHO,
                         SESSION).encode() for i in range(min(n_total + 1, 65536))]
    t_cpu0 = time.thread_time()
    t0 = time.perf_counter()
    for i in range(n_total):
        # keep to the schedule: frame i goes at t0 + i / rate
        while time.perf_counter() < t0 + i / rate:
            time.sleep(0.0005)
        bus.send(can.Message(arbitration_id=gid, data=frames[(i + 1) & 0xFFFF],
                             is_extended_id=False))
    out["sent"] = n_total
    out["send_wall_s"] = time.perf_counter() - t0
    out["sender_cpu_s"] = time.thread_time() - t_cpu0
    bus.shutdown()


class _Batched(can.Listener):
    """The former hand-off, for comparison only: frames into a deque in the Notifier's
    thread, drained on the loop 2 ms after the first of a batch."""

    def __init__(self, loop: asyncio.AbstractEventLoop, client: Digitizer) -> None:
        self.loop, self.client = loop, client
        self.pending: deque[can.Message] = deque()
        self.scheduled = False
        self.lock = threading.Lock()

    def on_message_received(self, msg: can.Message) -> None:
        with self.lock:
            self.pending.append(msg)
            if self.scheduled:
                return
            self.scheduled = True
        self.loop.call_soon_threadsafe(self.loop.call_later, 0.002, self.drain)

    def drain(self) -> None:
        with self.lock:
            items = list(self.pending)
            self.pending.clear()
            self.scheduled = False
        for m in items:
            self.client.handle(m)


class BatchedDigitizer(Digitizer):
    def _start_reader(self) -> None:
        super()._start_reader()
        assert self._notifier is not None and self._listener is not None
        self._notifier.remove_listener(self._listener)
        self._notifier.add_listener(_Batched(asyncio.get_running_loop(), self))


class AsyncReaderDigitizer(Digitizer):
    """For comparison only: python-can's AsyncBufferedReader and a task reading it."""

    def _start_reader(self) -> None:
        super()._start_reader()
        assert self._notifier is not None and self._listener is not None
        self._notifier.remove_listener(self._listener)
        reader = can.AsyncBufferedReader()
        self._notifier.add_listener(reader)
        self._pump = asyncio.create_task(self._read(reader))

    async def _read(self, reader: can.AsyncBufferedReader) -> None:
        async for msg in reader:
            self._handle_safely(msg)

    async def _stop_reader(self) -> None:
        self._pump.cancel()
        await super()._stop_reader()


KINDS: dict[str, type[Digitizer]] = {"client": Digitizer, "async": AsyncReaderDigitizer,
                                     "batched": BatchedDigitizer}
NAMES = {"client": "listener on the loop (the client)", "async": "AsyncBufferedReader + task",
         "batched": "batched hand-off (former)"}


async def one_run(rate: float, seconds: float, run: int, kind: str) -> dict[str, float]:
    channel = f"bench-{run}-{kind}"
    # the sender first encodes 65536 frames: a watchdog long enough to cover that
    client = KINDS[kind](DigitizerSettings(channel=channel, watchdog_s=5.0, session=SESSION))
    await client.start()
    out: dict[str, float] = {}
    n_total = int(rate * seconds)
    if n_total > 65535:
        raise SystemExit(f"{n_total} frames: one burst holds at most 65535")
    th = threading.Thread(target=sender, args=(channel, rate, seconds, out))
    cpu0, wall0 = time.process_time(), time.perf_counter()
    burst = asyncio.create_task(client.acquire(n_total))
    await asyncio.sleep(0)  # the ACQUIRE is out: the burst is waiting for frames
    th.start()
    b = await burst
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    th.join()
    await client.close()
    reader_cpu = cpu - out["sender_cpu_s"]
    return {"sent": out["sent"], "received": len(b.results), "missing": b.missing,
            "rate": out["sent"] / out["send_wall_s"], "reader_core": reader_cpu / wall}


def responder(bus: can.BusABC, stop: threading.Event) -> None:
    """Answers ACQUIRE n with n GateResults, consecutive counters, as fast as it can."""
    gid, cid = frame_id("GateResult"), frame_id("Control")
    counter = 0
    while not stop.is_set():
        msg = bus.recv(0.05)
        if msg is None or msg.arbitration_id != cid:
            continue
        ctl = Control.decode(bytes(msg.data))
        if ctl.command != Command.ACQUIRE:
            continue
        for _ in range(ctl.count):
            counter = (counter + 1) & 0xFFFF
            bus.send(can.Message(arbitration_id=gid, is_extended_id=False, data=GateResult(
                counter, 55.0, 81_000.0, GateStatus.ECHO, ctl.session).encode()))


async def burst_run(n: int, count: int, kind: str) -> dict[str, float]:
    channel = f"bench-bursts-{kind}"
    client = KINDS[kind](DigitizerSettings(channel=channel))
    await client.start()
    stop = threading.Event()
    bus = can.Bus(interface="virtual", channel=channel)  # on the channel before any ACQUIRE
    th = threading.Thread(target=responder, args=(bus, stop), daemon=True)
    th.start()
    try:
        await client.acquire(count)  # warm-up
        walls, missing = [], 0
        cpu0 = time.process_time()
        for _ in range(n):
            t0 = time.perf_counter()
            b = await client.acquire(count)
            walls.append(time.perf_counter() - t0)
            missing += b.missing
        cpu = time.process_time() - cpu0
    finally:
        stop.set()
        th.join()
        bus.shutdown()
        await client.close()
    return {"median_ms": float(np.median(walls)) * 1e3,
            "p95_ms": float(np.percentile(walls, 95)) * 1e3,
            "cpu_ms": cpu / n * 1e3, "missing": missing}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=8000.0)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--reader", choices=[*KINDS, "all"], default="client")
    ap.add_argument("--bursts", type=int, default=0)
    ap.add_argument("--count", type=int, default=8)
    a = ap.parse_args()
    kinds = list(KINDS) if a.reader == "all" else [a.reader]
    if a.bursts:
        for k in kinds:
            r = asyncio.run(burst_run(a.bursts, a.count, k))
            print(f"{NAMES[k]}: {a.bursts} bursts of {a.count}: burst {r['median_ms']:.2f} ms "
                  f"median, {r['p95_ms']:.2f} ms 95th percentile, {r['cpu_ms']:.2f} ms CPU "
                  f"per burst (the responder's included), missing {r['missing']:.0f}")
        return
    runs: dict[str, list[dict[str, float]]] = {k: [] for k in kinds}
    for i in range(a.runs):
        for k in kinds:  # alternately, so that both see the same load
            runs[k].append(asyncio.run(one_run(a.rate, a.seconds, i, k)))
    for k in kinds:
        name = NAMES[k]
        for i, r in enumerate(runs[k]):
            print(f"{name} run {i}: sent {r['sent']:.0f} at {r['rate']:.0f} frames/s, "
                  f"received {r['received']}, missing {r['missing']}, "
                  f"reader {r['reader_core']:.2f} core")
        med = float(np.median([r["reader_core"] for r in runs[k]]))
        lost = sum(r["sent"] - r["received"] for r in runs[k])
        print(f"{name}: median reader CPU {med:.2f} core (requirement < 0.5); frames lost "
              f"over all runs: {lost:.0f} (requirement 0)")


if __name__ == "__main__":
    main()
