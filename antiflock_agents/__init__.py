"""antiflock agents: the pure anti-flocking core, the wire schema, and the agent process over Zenoh."""

from .core import AgentCore, Pose
from .coverage import CoverageMap, Delta, decode_delta, encode_delta
from .errors import AntiflockError, ConfigError, DeltaDecodeError, ProtocolError
from .params import Params

__all__ = [
           "AgentCore",
           "AntiflockError",
           "ConfigError",
           "CoverageMap",
           "Delta",
           "DeltaDecodeError",
           "Params",
           "Pose",
           "ProtocolError",
           "decode_delta",
           "encode_delta",
]
