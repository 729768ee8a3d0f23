"""Errors every layer shares. Each carries a message meant for the user: what failed,
where, and with which value."""

from __future__ import annotations


class UscaldError(Exception):
    """Base of uscald's own errors."""


class NoEchoError(UscaldError, RuntimeError):
    """No echo at that pose: the beam misses the face, or the water path is out of range."""
