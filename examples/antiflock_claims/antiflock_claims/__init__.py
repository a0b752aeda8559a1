"""An example antiflock policy plug-in (see README.md): ``ClaimPolicy``."""

from .policy import ClaimPolicy

__all__ = ["ClaimPolicy"]
