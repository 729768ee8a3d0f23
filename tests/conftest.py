from __future__ import annotations

import asyncio
import os
import time
from collections.abc import Awaitable, Callable, Iterable, Iterator
from typing import Any, TypeVar

import numpy as np
import pytest
from service_daemon import Daemon

from uscald.config import CellConfig, load_cell, load_robot
from uscald.geometry import CalibrationBlock, TransducerMount
from uscald.kinematics import RobotModel
from uscald.sim.twin import MOUNT_ERRORS, GeometricTwin, HiddenTruth, noise_profile

T = TypeVar("T")


@pytest.fixture(scope="session")
def robot() -> RobotModel:
    return load_robot()


@pytest.fixture(scope="session")
def cell() -> CellConfig:
    return load_cell()


@pytest.fixture(scope="session")
def mount(cell: CellConfig) -> TransducerMount:
    return cell.transducer.to_mount()


@pytest.fixture(scope="session")
def block(cell: CellConfig) -> CalibrationBlock:
    return cell.block.to_block()


def make_twin(
    robot: RobotModel,
    block: CalibrationBlock,
    mount: TransducerMount,
    seed: int,
    noise: str = "none",
    errors: str = "realistic",
    offsets_deg: np.ndarray | None = None,
) -> GeometricTwin:
    """A twin whose arm IS the nominal model (no D-H errors): a fit with `robot` has no
    model error, so a test on it says nothing about model error. Tests about a truth
    with its own kinematics draw one with HiddenTruth.draw(robot=, model=)
    (tests/test_model_errors.py)."""
    prof = noise_profile(noise)
    truth = HiddenTruth.draw(
        np.random.default_rng(seed), block, mount, offsets_deg=offsets_deg,
        errors=MOUNT_ERRORS[errors], noise=prof,
    )
    return GeometricTwin(robot, truth, prof, seed)


# The phases in which the arm moves. A test that needs a run going waits for one of them
# in the run's events (the daemon replays the current phase to a late subscriber), never
# for one phase in particular: a loaded machine may open the stream after it.
MOVING = ("teach", "coarse", "fine")


def arm_moving(event: str, data: dict[str, Any]) -> bool:
    """`until` for service_daemon.events: a progress event of a phase that moves the arm."""
    return event == "progress" and data.get("phase") in MOVING


async def eventually(cond: Callable[[], bool], what: str, timeout_s: float = 30.0) -> None:
    """Wait for a state, polled every 5 ms. The deadline only catches a hang: it is no
    window the test depends on (a loaded machine is slower, never wrong)."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout_s:g} s: {what}")
        await asyncio.sleep(0.005)


async def each_concurrently(items: Iterable[T], fn: Callable[[T], Awaitable[None]],
                            limit: int = 8) -> None:
    """`await fn(item)` for every item, at most `limit` at a time: a sweep of independent
    rigs (each its own emulator, proxy and ports) whose time is spent waiting on the links'
    timeouts, not computing. The first failure is raised once all have ended."""
    gate = asyncio.Semaphore(limit)

    async def one(item: T) -> None:
        async with gate:
            await fn(item)

    results = await asyncio.gather(*(one(i) for i in items), return_exceptions=True)
    for r in results:
        if isinstance(r, BaseException):
            raise r


def teach_poses(cell: CellConfig) -> list[tuple[np.ndarray, int]]:
    return [(np.array(t.joints_deg), t.face) for t in cell.teach]


@pytest.fixture
def daemons() -> Iterator[list[Daemon]]:
    """`uscald serve` subprocesses the test starts (tests/service_daemon.py), stopped
    after it."""
    started: list[Daemon] = []
    yield started
    for d in started:
        d.stop()


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """`-n auto`: one worker more than the cores. About 40 % of the suite's time is spent
    waiting (daemons starting, links timing out, runs paced by the emulated cell): with
    one worker a core, a core idles while its worker waits (a run of the suite summed
    908 s of test time on 2 workers for 567 s of CPU)."""
    return (os.cpu_count() or 1) + 1


# The files whose tests each take tens of seconds (daemons, whole runs): collected first,
# so that pytest-xdist's workers start on them and the light tests fill the end instead of
# one long test running alone on one core.
_HEAVY_FIRST = ("test_service_", "test_resilience_", "test_calibration", "test_check",
                "test_compensation", "test_cli")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    def heavy(item: pytest.Item) -> int:
        name = item.path.name
        return 0 if any(name.startswith(p) for p in _HEAVY_FIRST) else 1

    items.sort(key=heavy)  # stable: each file's own order kept
