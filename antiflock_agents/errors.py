"""The project's error hierarchy: every error raised on purpose derives from one root.

    AntiflockError            -- exit status 1 unless a subclass says otherwise
    ├── ConfigError           -- the user's input is wrong (names the field; status 2)
    │   ├── ScenarioError     -- a scenario file is wrong (every problem, ``FILE: key: reason``)
    │   └── SecurityError     -- a certificate, key or secure directory is missing or wrong
    ├── ProtocolError         -- a peer sent something we cannot accept (counted, never fatal)
    │   └── DeltaDecodeError  -- a coverage-map delta is malformed
    ├── BusError              -- no Zenoh session could be opened (status 1)
    ├── ClaimError            -- another live process already holds this identity (status 5)
    ├── PolicyError           -- a policy broke its contract (a wrong return value; status 1)
    └── RunError              -- a run could not be carried out (status 1)

Local misuse of an API (wrong argument types from our own code) raises the usual
``TypeError``/``ValueError``: that is a bug and shows its traceback. ``deploy.cli.main``
maps an :class:`AntiflockError` to one line on stderr and :attr:`exit_code`, in one place.
"""

from __future__ import annotations

__all__ = ["AntiflockError", "BusError", "ClaimError", "ConfigError", "DeltaDecodeError", "PolicyError",
           "ProtocolError", "RunError", "ScenarioError", "SecurityError"]


class AntiflockError(Exception):
    """Base of every error this project raises on purpose."""

    exit_code = 1


class ConfigError(AntiflockError, ValueError):
    """A configuration value is invalid. ``field`` names it, ``reason`` says why."""

    exit_code = 2

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


class ScenarioError(ConfigError):
    """A scenario file has mistakes: ``problems`` lists every one as (key, reason)."""

    def __init__(self, path: str, problems: list[tuple[str, str]]) -> None:
        self.path = path
        self.problems = problems
        AntiflockError.__init__(self, "\n".join(f"{path}: {key}: {why}" for key, why in problems))
        self.field, self.reason = (problems[0] if problems else ("(file)", "invalid"))


class SecurityError(ConfigError):
    """Secure mode cannot start: a certificate or key is missing, unreadable, expired, not
    signed by the run's CA, or made for another identity."""


class ProtocolError(AntiflockError, ValueError):
    """A message from a peer is malformed, out of range or not ours to accept. ``reason``
    is a short, bounded category (no payload values): receivers count by it."""

    def __init__(self, message: str, reason: str | None = None) -> None:
        super().__init__(message)
        self.reason = reason or message


class DeltaDecodeError(ProtocolError):
    """An encoded coverage-map delta cannot be decoded."""


class BusError(AntiflockError, ConnectionError):
    """No Zenoh session could be opened (nothing listening where we connect, a bad config)."""


class ClaimError(AntiflockError):
    """Another live process already holds this identity (the same agent id, the same run's
    world, the same host name): this one refuses to start."""

    exit_code = 5


class PolicyError(AntiflockError):
    """A policy broke the agent API's contract: ``decide`` returned something that is not a
    :class:`~antiflock_agents.api.Decision`, or one with a non-finite or missing steering
    value. A bug of the policy, named in one line; ``antiflock policy check`` finds it
    before a run."""


class RunError(AntiflockError, RuntimeError):
    """A run could not be carried out (a child failed to start, a supervisor never answered)."""


class Interrupted(AntiflockError):
    """A signal ended a long computation that could not be awaited (rebuilding a resumed run's
    state): nothing was written; the process exits with 130."""

    exit_code = 130
