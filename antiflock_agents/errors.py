"""The project's error hierarchy.

    AntiflockError
    ├── ConfigError        -- the user's configuration is wrong (names the field)
    └── ProtocolError      -- a peer sent something we cannot accept
        └── DeltaDecodeError  -- a coverage-map delta is malformed

Local misuse of an API (wrong argument types from our own code) raises the usual
``TypeError``/``ValueError``; these classes are for faults the user or a peer caused.
"""

from __future__ import annotations

__all__ = ["AntiflockError", "ConfigError", "DeltaDecodeError", "ProtocolError"]


class AntiflockError(Exception):
    """Base of every error this project raises on purpose."""


class ConfigError(AntiflockError, ValueError):
    """A configuration value is invalid. ``field`` names it, ``reason`` says why."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


class ProtocolError(AntiflockError, ValueError):
    """A message from a peer is malformed, out of range or not ours to accept."""


class DeltaDecodeError(ProtocolError):
    """An encoded coverage-map delta cannot be decoded."""
