"""Emulated digitizer on a python-can bus (the `virtual` interface in tests and the demo).

Follows drivers/pulser/digitizer.dbc: GateConfig is answered by GateConfigAck, Control
ACQUIRE fires Count pulses (one GateResult each, counters consecutive, at the
pulser's PRF on the world's clock) and SEND_ASCAN sends the last A-scan over ISO-TP;
at its node's ids, every frame it sends carrying the session of the request behind it,
and a frame of another session than the one in force not acted on during a burst
(DIGITIZER.md, Node and session).
Each pulse is computed from the world (uscald.sim.echo): the real beam against the real
block at the arm's real pose, the pulser's gain and energy, the water's sound speed.

Its clock (DIGITIZER.md, Time) is the world's, offset and drifting (`DeviceClock`):
ACQUIRE_STAMPED sends each pulse's firing time on it (GateStamp), and every edge of the
world's sync wire (the controller's sync pulse) is latched on it and sent (SyncStamp).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections import deque
from dataclasses import dataclass

import can
import cantools
import isotp
import numpy as np

from uscald.protocols.digitizer_can import (
    AckStatus,
    AscanHeader,
    Command,
    Control,
    GateConfig,
    GateConfigAck,
    GateResult,
    GateStamp,
    GateStatus,
    SyncStamp,
    frame_id,
    isotp_ids,
)
from uscald.sim.echo import SAMPLE_RATE_HZ, ProbeModel, a_scan, echo_geometry, gate
from uscald.sim.world import CellWorld

log = logging.getLogger("uscald.sim.digitizer")
ASCAN_SAMPLES = 2000


@dataclass(frozen=True)
class DeviceClock:
    """The digitizer's free-running clock: the world's time offset by `offset_s` and
    running `drift_ppm` fast, in whole microseconds, 32 bits (DIGITIZER.md, Time)."""

    offset_s: float = 100.0
    drift_ppm: float = 30.0

    def us(self, t_world_s: float) -> int:
        return math.floor((t_world_s + self.offset_s) * (1.0 + 1e-6 * self.drift_ppm)
                          * 1e6) % 2**32


class DigitizerEmulator:
    def __init__(self, world: CellWorld, bus: can.BusABC, probe: ProbeModel | None = None,
                 node: int = 1, clock: DeviceClock | None = None) -> None:
        self.world = world
        self.clock = clock or DeviceClock()
        self.sync_edges = 0  # rising edges seen on SYNC (16 bits on the wire)
        # (pulse counter, world time fired): what a test compares a stamp with
        self.fired: deque[tuple[int, float]] = deque(maxlen=4096)
        self.node = node
        self.bus = bus
        self.probe = probe or ProbeModel()
        self.config = GateConfig(start_ns=20_000.0, width_ns=190_000.0, threshold_pct=10.0,
                                 averaging=1)
        self.counter = 0
        self.pulses = 0
        self.compute_s = 0.0  # wall time spent synthesising pulses
        self.bad_frames = 0
        self.session = 0  # the session in force (none at power-up)
        self.foreign_frames = 0  # frames of another session not acted on (a burst ran)
        self.last_scan: tuple[np.ndarray, float] | None = None
        self._burst: asyncio.Task[None] | None = None
        self._reader = can.AsyncBufferedReader()
        self._notifier: can.Notifier | None = None
        self._task: asyncio.Task[None] | None = None
        self._isotp: isotp.NotifierBasedCanStack | None = None
        self._ids = {frame_id("GateConfig", node): self._on_config,
                     frame_id("Control", node): self._on_control}

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._notifier = can.Notifier(self.bus, [self._reader], timeout=0.1, loop=loop)
        host_id, own_id = isotp_ids(self.node)
        self._isotp = isotp.NotifierBasedCanStack(
            self.bus, self._notifier,
            address=isotp.Address(isotp.AddressingMode.Normal_11bits, txid=own_id,
                                  rxid=host_id),
            params={"blocking_send": False, "tx_data_min_length": 8},
        )
        self._isotp.start()
        self._task = asyncio.create_task(self._serve())
        self.world.sync_wire.listeners.append(self._on_sync_edge)

    async def close(self) -> None:
        with contextlib.suppress(ValueError):
            self.world.sync_wire.listeners.remove(self._on_sync_edge)
        for t in (self._burst, self._task):
            if t is not None:
                t.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await t
        if self._isotp is not None:
            self._isotp.stop()
        if self._notifier is not None:
            # Notifier.stop() joins its thread for up to its timeout: not on the loop.
            await asyncio.to_thread(self._notifier.stop)

    async def _serve(self) -> None:
        while True:
            msg = await self._reader.get_message()
            handler = self._ids.get(msg.arbitration_id)
            if handler is None or msg.is_error_frame:
                continue
            try:
                await handler(bytes(msg.data))
            except (ValueError, KeyError, cantools.database.DecodeError) as exc:
                self.bad_frames += 1
                log.warning("digitizer: bad frame 0x%x %s: %s", msg.arbitration_id,
                            bytes(msg.data).hex(), exc)

    def _send(self, name: str, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=frame_id(name, self.node), data=data,
                                  is_extended_id=False))

    @property
    def busy(self) -> bool:
        return self._burst is not None and not self._burst.done()

    async def _on_config(self, data: bytes) -> None:
        cfg, session = GateConfig.decode_frame(data)
        ok = (cfg.width_ns >= 10 and 1 <= cfg.averaging <= 64 and 0 <= cfg.threshold_pct <= 100)
        if self.busy and session != self.session:
            self.foreign_frames += 1
        status = AckStatus.BUSY if self.busy else (AckStatus.OK if ok else AckStatus.BAD_VALUE)
        if status == AckStatus.OK:
            self.config, self.session = cfg, session
        self._send("GateConfigAck", GateConfigAck(status, self.config, session).encode())

    async def _on_control(self, data: bytes) -> None:
        ctl = Control.decode(data)
        if ctl.command != Command.STOP:  # any host may end a burst
            if self.busy and ctl.session != self.session:
                self.foreign_frames += 1  # another host's, while a burst runs: ignored
                return
            if not self.busy:
                self.session = ctl.session
        if ctl.command == Command.STOP:
            if self._burst is not None:
                # STOP ends the burst now: the task, cancelled at its next await, sends
                # nothing more, and a GateConfig or ACQUIRE right behind is not BUSY
                self._burst.cancel()
                self._burst = None
        elif ctl.command in (Command.ACQUIRE, Command.ACQUIRE_STAMPED):
            if not self.busy:
                self._burst = asyncio.create_task(self._fire(
                    ctl.count, ctl.session, ctl.command == Command.ACQUIRE_STAMPED))
        elif ctl.command == Command.SEND_ASCAN and self.last_scan is not None:
            counts, t0 = self.last_scan
            # At most ASCAN_SAMPLES around the peak: an ISO-TP frame holds 4095 bytes.
            i = int(np.argmax(np.abs(counts)))
            lo = max(0, min(i - ASCAN_SAMPLES // 2, len(counts) - ASCAN_SAMPLES))
            counts = counts[lo : lo + ASCAN_SAMPLES]
            t0 = t0 + lo * 1e9 / SAMPLE_RATE_HZ
            payload = AscanHeader(self.counter, len(counts), t0, ctl.session).encode() + \
                counts.astype("<i2").tobytes()
            assert self._isotp is not None
            # the transfer holds the next pulse back (ISO-TP over the bus: the physics'
            # time per kB; 0 in the ideal cell)
            await self.world.clock.sleep(
                len(payload) / 1024 * self.world.physics.timing.ascan_transfer_s_per_kb)
            self._isotp.send(payload)

    def pulse(self, session: int = 0) -> GateResult:
        """One pulse: the echo of the world as it is now, gated (`compute_s` counts what
        the emulator's own synthesis costs, which no real digitizer adds to a run)."""
        t0 = time.perf_counter()
        try:
            return self._pulse(session)
        finally:
            self.compute_s += time.perf_counter() - t0

    def _pulse(self, session: int) -> GateResult:
        w = self.world
        geo = echo_geometry(w.truth_robot, w.truth.mount, w.truth.block, w.true_joints_rad(),
                            self.probe.beyond_edge_mm)
        cfg = self.config
        acc = None
        for _ in range(cfg.averaging):
            counts, t0 = a_scan(geo, self.probe, w.water_temperature_c(),
                                float(w.pulser["GN"]), float(w.pulser["EN"]), cfg.start_ns,
                                cfg.width_ns, w.rng)
            acc = counts if acc is None else acc + counts
        assert acc is not None
        counts = np.round(acc / cfg.averaging)
        self.last_scan = (counts, t0)
        amp, tof, found, sat = gate(counts, t0, cfg.threshold_pct)
        status = (GateStatus.SATURATED if sat else GateStatus.ECHO) if found else GateStatus.NO_ECHO
        self.counter = (self.counter + 1) & 0xFFFF
        self.pulses += 1
        return GateResult(self.counter, min(amp, 102.375), tof, status, session)

    def _on_sync_edge(self, t_world_s: float) -> None:
        """A rising edge on SYNC: the clock latched at it, sent at once."""
        self.sync_edges += 1
        self._send("SyncStamp", SyncStamp(self.sync_edges & 0xFFFF, self.clock.us(t_world_s),
                                          self.session).encode())

    async def _fire(self, count: int, session: int, stamped: bool = False) -> None:
        prf = float(self.world.pulser["PR"])
        for i in range(count):
            fired_at = self.world.clock.now()
            result = self.pulse(session)
            self._send("GateResult", result.encode())
            self.fired.append((result.pulse_counter, fired_at))
            if stamped:
                self._send("GateStamp", GateStamp(result.pulse_counter,
                                                  self.clock.us(fired_at), session).encode())
            if i == count - 1:
                break  # the burst ends with its last GateResult (DIGITIZER.md): not BUSY after
            await self.world.clock.sleep(1.0 / prf)
            if i % 32 == 31:
                await asyncio.sleep(0)
