"""The emulated cell: one world behind the three emulators, on real transports."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import can
import numpy as np

from uscald.config import CellConfig
from uscald.kinematics import Array, RobotModel
from uscald.sim import UDP_MULTICAST_GROUP, UDP_MULTICAST_PORT, Endpoints
from uscald.sim.controller import ControllerEmulator
from uscald.sim.digitizer import DigitizerEmulator
from uscald.sim.echo import ProbeModel, ProbeTolerance, draw_probe
from uscald.sim.physics import DEFAULT_PHYSICS
from uscald.sim.pulser import PulserEmulator
from uscald.sim.world import CellWorld


class EmulatedCell:
    """The three emulators around one world. The digitizer's bus is python-can's
    `virtual` (this process only) or `udp_multicast` (any process on this machine:
    `can_port` keeps cells apart; cells on one port need distinct `can_node`s)."""

    def __init__(self, robot: RobotModel, cell: CellConfig, seed: int, *,
                 offsets_deg: Array | None = None, noise: str = "realistic",
                 time_scale: float = 0.0, can_interface: str = "virtual",
                 can_channel: str | None = None, can_port: int = UDP_MULTICAST_PORT,
                 can_node: int = 1,
                 controller_data: Path | None = None, model: str | None = None,
                 within_tolerances: bool = True, physics: str = DEFAULT_PHYSICS,
                 beam: str | None = None, squint_tol_deg: float | None = None) -> None:
        if can_interface not in ("virtual", "udp_multicast"):
            raise ValueError(f"can_interface {can_interface!r}: the emulated digitizer runs "
                             "on 'virtual' or 'udp_multicast'")
        # the truth: CellWorld.build's (D-H errors and the cell's tolerances by default)
        self.world = CellWorld.build(robot, cell, seed, offsets_deg=offsets_deg, noise=noise,
                                     time_scale=time_scale, model=model,
                                     within_tolerances=within_tolerances, physics=physics,
                                     squint_tol_deg=squint_tol_deg)
        # controller_data: the file the emulated controller persists its correction in
        self.controller = ControllerEmulator(self.world, data_file=controller_data)
        self.pulser = PulserEmulator(self.world)
        self.can_interface = can_interface
        self.can_channel = can_channel or (
            f"uscald-sim-{seed}" if can_interface == "virtual" else UDP_MULTICAST_GROUP)
        self.can_port = can_port
        self.can_node = can_node
        # The cell's probe: the physics profile's beam (uscald.sim.echo.BEAMS; `beam`
        # overrides it) and, where the profile says so, a real probe that departs from
        # its certificate (drawn from a generator of its own); no noise: no electronic
        # noise and no trigger jitter.
        phys = self.world.physics
        beam = beam or phys.beam
        quiet = {} if noise == "realistic" else {"snr_db": 300.0, "trigger_jitter_ns": 0.0}
        spec = cell.transducer.probe.to_spec()
        if phys.probe_frequency_tol > 0 or phys.probe_diameter_tol > 0:
            self.probe = draw_probe(spec, np.random.default_rng([seed, 4]),
                                    ProbeTolerance(phys.probe_frequency_tol,
                                                   phys.probe_diameter_tol),
                                    beam=beam, **quiet)
        else:
            self.probe = ProbeModel.from_spec(spec, beam=beam, **quiet)
        self.bus: can.BusABC | None = None
        self.digitizer: DigitizerEmulator | None = None

    async def start(self, controller_port: int = 0, state_port: int = 0,
                    pulser_port: int = 0, digitizer: bool = True) -> Endpoints:
        m, s = await self.controller.start(controller_port, state_port)
        url = await self.pulser.start(pulser_port)
        if digitizer:
            extra: dict[str, Any] = (
                {"port": self.can_port} if self.can_interface == "udp_multicast" else {})
            self.bus = can.Bus(interface=self.can_interface, channel=self.can_channel, **extra)
            self.digitizer = DigitizerEmulator(self.world, self.bus, self.probe,
                                               node=self.can_node)
            await self.digitizer.start()
        return Endpoints("127.0.0.1", m, s, url, self.can_interface, self.can_channel,
                         self.can_port if self.can_interface == "udp_multicast" else None,
                         self.can_node)

    async def close(self) -> None:
        if self.digitizer is not None:
            await self.digitizer.close()
        if self.bus is not None:
            self.bus.shutdown()
        await self.pulser.close()
        await self.controller.close()
