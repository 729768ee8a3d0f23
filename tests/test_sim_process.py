"""`uscald sim` in its own process: all three devices reached from another process, the
digitizer over python-can's udp_multicast, as a daemon reaches a real cell."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections.abc import Iterator

import numpy as np
import pytest

from uscald.calibration import DeviceEndpoints, close_devices, open_devices
from uscald.protocols.digitizer_can import GateConfig, GateStatus

PORT = 43113 + 100 + os.getpid() % 1000  # a bus of this test's own


@pytest.fixture
def sim() -> Iterator[dict]:  # type: ignore[type-arg]
    p = subprocess.Popen(
        [sys.executable, "-m", "uscald", "sim", "--seed", "4", "--can-port", str(PORT)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert p.stdout is not None
        line = p.stdout.readline()
        assert line, p.stderr.read() if p.stderr else ""
        yield json.loads(line)
    finally:
        p.send_signal(signal.SIGINT)
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()


def test_the_json_line_names_every_endpoint(sim: dict) -> None:  # type: ignore[type-arg]
    assert sim["digitizer"] == {"interface": "udp_multicast", "channel": "239.74.163.2",
                                "port": PORT, "node": 1}
    assert sim["pulser"]["url"].startswith("socket://127.0.0.1:")
    assert sim["controller"]["host"] == "127.0.0.1"


async def test_another_process_reaches_all_three_devices(sim: dict, robot) -> None:  # type: ignore[no-untyped-def,type-arg]
    devices = await open_devices(robot, DeviceEndpoints.of(sim))
    try:
        assert (await devices.controller.version())[3] == 6
        assert float(await devices.pulser.query("WT")) == pytest.approx(20.0, abs=1.0)
        q = await devices.controller.read_joints()
        moved = await devices.controller.move_joints(q + np.array([0, 0, 0, 0, 1.0, 0]), 10.0)
        assert moved[4] == pytest.approx(q[4] + 1.0)
        cfg = GateConfig(20_000.0, 190_000.0, 10.0, 1)
        assert await devices.digitizer.configure_gate(cfg) == cfg
        burst = await devices.digitizer.acquire(50)
        assert len(burst.results) + burst.missing == 50
        assert len(burst.results) >= 45
        assert all(r.status in (GateStatus.NO_ECHO, GateStatus.ECHO) for r in burst.results)
        counter, t0, samples = await devices.digitizer.read_ascan()
        assert len(samples) > 100 and counter == burst.results[-1].pulse_counter
    finally:
        await close_devices(devices)
