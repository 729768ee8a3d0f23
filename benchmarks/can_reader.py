"""The digitizer client's reader under a saturated 1 Mbit/s bus.

A classic CAN frame with 8 data bytes and an 11-bit id is about 125 bits on the wire
with stuffing, so a saturated 1 Mbit/s bus carries about 8,000 frames per second. A
sender thread puts GateResult frames with consecutive pulse counters on a python-can
virtual bus at that rate for `--seconds`; the real `Digitizer` client reads them
(Notifier thread, hand-off to the event loop, decode, gap counting). Printed: frames
sent and received, counter gaps, and the reader's CPU use (process CPU time less the
sender thread's own, over wall time). Repeated `--runs` times; medians printed.

Usage: python benchmarks/can_reader.py [--rate 8000] [--seconds 5] [--runs 3]
"""

from __future__ import annotations

import argparse
import asyncio
import threading
import time

import can
import numpy as np

from uscald.devices.digitizer import Digitizer, DigitizerSettings
from uscald.protocols.digitizer_can import GateResult, GateStatus, frame_id


def sender(channel: str, rate: float, seconds: float, out: dict[str, float]) -> None:
    bus = can.Bus(interface="virtual", channel=channel)
    gid = frame_id("GateResult")
    frames = [GateResult(i & 0xFFFF, 55.0, 81_000.0 + i % 100, GateStatus.ECHO).encode()
              for i in range(65536)]
    n_total = int(rate * seconds)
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


async def one_run(rate: float, seconds: float, run: int) -> dict[str, float]:
    channel = f"bench-{run}"
    client = Digitizer(DigitizerSettings(channel=channel))
    await client.start()
    out: dict[str, float] = {}
    th = threading.Thread(target=sender, args=(channel, rate, seconds, out))
    cpu0, wall0 = time.process_time(), time.perf_counter()
    th.start()
    while th.is_alive():
        await asyncio.sleep(0.05)
        while not client._results.empty():  # a consumer, as acquire() would be
            client._results.get_nowait()
    await asyncio.sleep(0.2)  # the last frames
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    await client.close()
    reader_cpu = cpu - out["sender_cpu_s"]
    return {"sent": out["sent"], "received": client.counters.gate_results,
            "missing": client.counters.missing, "rate": out["sent"] / out["send_wall_s"],
            "reader_core": reader_cpu / wall}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=8000.0)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--runs", type=int, default=3)
    a = ap.parse_args()
    runs = [asyncio.run(one_run(a.rate, a.seconds, i)) for i in range(a.runs)]
    for i, r in enumerate(runs):
        print(f"run {i}: sent {r['sent']:.0f} at {r['rate']:.0f} frames/s, received "
              f"{r['received']}, counter gaps {r['missing']}, reader {r['reader_core']:.2f} core")
    med = float(np.median([r["reader_core"] for r in runs]))
    lost = sum(r["sent"] - r["received"] for r in runs)
    print(f"median reader CPU: {med:.2f} core (requirement < 0.5); frames lost over all "
          f"runs: {lost:.0f} (requirement 0)")


if __name__ == "__main__":
    main()
