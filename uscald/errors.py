"""Errors every layer shares. Each carries a message meant for the user: what failed,
where, and with which value."""

from __future__ import annotations


class UscaldError(Exception):
    """Base of uscald's own errors."""


class NoEchoError(UscaldError, RuntimeError):
    """No echo at that pose: the beam misses the face, or the water path is out of range."""


class DeviceError(UscaldError):
    """A device failed; the message names the device, the endpoint and what happened."""


class RobotError(DeviceError):
    """The robot controller failed or refused."""


class RobotTimeoutError(RobotError, TimeoutError):
    """The controller did not answer in time."""


class RobotConnectionError(RobotError, ConnectionError):
    """The link to the controller is down or was lost."""


class RobotRejectedError(RobotError):
    """The controller understood the request and refused it (result code in .result)."""

    def __init__(self, message: str, result: int) -> None:
        super().__init__(message)
        self.result = result


class RobotStateStaleError(RobotError):
    """The controller's state stream went quiet: motion is stopped."""


class MotionLimitError(RobotError, ValueError):
    """A motion command would leave the joint ranges, the workspace or the speed cap."""


class CorrectionVerifyError(RobotError):
    """The read-back of a joint-correction write does not match what was written."""


class RobotProtocolError(RobotError):
    """The controller speaks another protocol version (or another arm) than the daemon."""


class CorrectionNotAppliedError(RobotConnectionError):
    """The link failed during a correction request; reading back after reconnecting
    showed that the controller did not apply it (it still holds .version)."""

    def __init__(self, message: str, version: int) -> None:
        super().__init__(message)
        self.version = version
