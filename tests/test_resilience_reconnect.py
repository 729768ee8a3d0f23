"""Reconnect within a run (issue 20, item 3): the controller's links cut in the middle of
a search at one pose (the cut point drawn from the seed: after so many bytes of that
search) and refused for a while. Back within the run's reconnect budget, the run goes
on at the pose it was at, the arm stopped meanwhile (the controller stops it when its
client goes), and the reconnect is in the run's notes (its record and report); down
beyond the budget, the run fails naming the controller's link."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass, field

import numpy as np
import pytest
from conftest import eventually
from fakes.tcp_proxy import FaultyTcpProxy

from uscald.calibration import (
    CalibrationFailedError,
    CellDevices,
    DeviceEndpoints,
    MeasuredObservation,
    RunOptions,
    close_devices,
    open_devices,
    run_calibration,
)
from uscald.config import CellConfig
from uscald.kinematics import RobotModel
from uscald.sim.cell import EmulatedCell


@dataclass
class Cut:
    """Both controller links through proxies; `at()` cuts the motion link after `n` more
    bytes and refuses new connections to both until `back()`."""

    motion: FaultyTcpProxy
    state: FaultyTcpProxy
    emu: EmulatedCell
    in_motion_while_down: list[int] = field(default_factory=list)

    def at(self, n: int) -> None:
        self.motion.refuse = self.state.refuse = True
        self.motion.cut_after(n)

    @property
    def happened(self) -> bool:
        return self.motion.refuse and self.motion.faults.cut_after_bytes is None

    def back(self) -> None:
        self.in_motion_while_down.append(self.emu.controller.status().in_motion)
        self.motion.refuse = self.state.refuse = False


@asynccontextmanager
async def proxied(robot: RobotModel, cell: CellConfig, seed: int
                  ) -> AsyncIterator[tuple[EmulatedCell, Cut, CellDevices]]:
    emu = EmulatedCell(robot, cell, seed, can_channel=f"reconnect-{seed}-{id(cell)}")
    ends = await emu.start()
    motion = FaultyTcpProxy("127.0.0.1", ends.motion_port, seed=seed)
    state = FaultyTcpProxy("127.0.0.1", ends.state_port, seed=seed)
    d = ends.as_dict()
    d["controller"]["motion_port"], d["controller"]["state_port"] = (await motion.start(),
                                                                     await state.start())
    devices = await open_devices(robot, DeviceEndpoints.of(d))
    try:
        yield emu, Cut(motion, state, emu), devices
    finally:
        motion.refuse = state.refuse = False
        await close_devices(devices)
        await motion.close()
        await state.close()
        await emu.close()


async def _outage(cut: Cut, down_s: float) -> None:
    """Once the cut happened, the link stays down `down_s`, then comes back."""
    await eventually(lambda: cut.happened, "the cut")
    await asyncio.sleep(down_s)
    cut.back()


@pytest.mark.parametrize("seed", range(3))
async def test_a_link_cut_at_one_pose_is_waited_for_and_the_run_goes_on(
        robot: RobotModel, cell: CellConfig, seed: int) -> None:
    rng = np.random.default_rng(seed)
    at_obs, n_bytes = int(rng.integers(3, 9)), int(rng.integers(40, 800))
    async with proxied(robot, cell, seed) as (emu, cut, devices):
        taken: list[MeasuredObservation] = []
        outage: list[asyncio.Task[None]] = []

        def sink(m: MeasuredObservation) -> None:
            taken.append(m)
            if m.index == at_obs:  # the next search: its link cut after n_bytes
                cut.at(n_bytes)
                outage.append(asyncio.create_task(_outage(cut, float(rng.uniform(0.3, 1.0)))))

        # a short run, its sigma checks eased: a reconnect, not the accuracy, is under test
        # (8 fine poses leave J2's sigma at the cell's 0.01 deg for some seeds)
        eased = cell.model_copy(update={"checks": cell.checks.model_copy(
            update={"max_offset_sigma_deg": 0.05})})
        run = await run_calibration(robot, eased, devices, RunOptions.for_cell(
            eased, seed=seed, fine_poses=6, dry_run=True, reconnect_budget_s=5.0), sink=sink)
        await outage[0]
        assert cut.in_motion_while_down == [0]  # the arm stopped meanwhile
        assert devices.controller.counters.lost >= 1 and devices.controller.counters.connects >= 2
        notes = [n for n in run.notes if "link lost" in n]
        assert len(notes) == 1 and "controller link lost" in notes[0], run.notes
        assert "the pose measured again" in notes[0]
        cut_at = int(notes[0].split("observation ")[1].split()[0])
        assert at_obs < cut_at < len(taken)  # a later search, and that pose was measured
        # every pose measured, none skipped: the run went on where it was
        assert run.missed == 0 and run.result.n_observations == len(taken) > at_obs + 1
        assert not emu.world.arm.moving


async def test_a_link_down_beyond_the_budget_fails_the_run_naming_it(
        robot: RobotModel, cell: CellConfig) -> None:
    async with proxied(robot, cell, 7) as (emu, cut, devices):
        def sink(m: MeasuredObservation) -> None:
            if m.index == 4:
                cut.at(500)  # and never back

        with pytest.raises(CalibrationFailedError,
                           match=r"controller link lost at observation 5 \(face \S+\) and not "
                                 r"back within 0\.6 s \(the reconnect budget\): controller "
                                 r"127\.0\.0\.1:\d+: ") as err:
            await run_calibration(robot, cell, devices, RunOptions.for_cell(
                cell, seed=7, fine_poses=6, dry_run=True, reconnect_budget_s=0.6), sink=sink)
        assert err.value.phase.value in ("teach", "coarse")
        assert cut.happened
        with contextlib.suppress(Exception):
            cut.back()
        assert emu.controller.status().in_motion == 0 and not emu.world.arm.moving
