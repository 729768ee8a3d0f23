"""The emulated cell: one world behind the three emulators, on real transports."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import can

from uscald.config import CellConfig
from uscald.kinematics import Array, RobotModel
from uscald.sim.controller import ControllerEmulator
from uscald.sim.digitizer import DigitizerEmulator
from uscald.sim.pulser import PulserEmulator
from uscald.sim.world import CellWorld


@dataclass
class Endpoints:
    host: str
    motion_port: int
    state_port: int
    pulser_url: str
    can_interface: str
    can_channel: str

    def as_dict(self) -> dict[str, Any]:
        return {
            "controller": {"host": self.host, "motion_port": self.motion_port,
                           "state_port": self.state_port},
            "pulser": {"url": self.pulser_url},
            "digitizer": {"interface": self.can_interface, "channel": self.can_channel},
        }


class EmulatedCell:
    def __init__(self, robot: RobotModel, cell: CellConfig, seed: int, *,
                 offsets_deg: Array | None = None, noise: str = "realistic",
                 time_scale: float = 0.0, can_channel: str | None = None) -> None:
        self.world = CellWorld.build(robot, cell, seed, offsets_deg=offsets_deg, noise=noise,
                                     time_scale=time_scale)
        self.controller = ControllerEmulator(self.world)
        self.pulser = PulserEmulator(self.world)
        self.can_channel = can_channel or f"uscald-sim-{seed}"
        self.bus: can.BusABC | None = None
        self.digitizer: DigitizerEmulator | None = None

    async def start(self, controller_port: int = 0, state_port: int = 0,
                    pulser_port: int = 0, digitizer: bool = True) -> Endpoints:
        m, s = await self.controller.start(controller_port, state_port)
        url = await self.pulser.start(pulser_port)
        if digitizer:
            self.bus = can.Bus(interface="virtual", channel=self.can_channel)
            self.digitizer = DigitizerEmulator(self.world, self.bus)
            await self.digitizer.start()
        return Endpoints("127.0.0.1", m, s, url, "virtual", self.can_channel)

    async def close(self) -> None:
        if self.digitizer is not None:
            await self.digitizer.close()
        if self.bus is not None:
            self.bus.shutdown()
        await self.pulser.close()
        await self.controller.close()
