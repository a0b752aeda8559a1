"""Counting rejected input by reason, with a bounded number of reasons.

Every receiver (world, agent, supervisor) rejects what it cannot accept and counts it by
a short reason (a :class:`~antiflock_agents.errors.ProtocolError`'s ``reason``: a field
and a problem, never a payload value or a key). However varied the junk, the table keeps
at most ``limit`` reasons; the rest are counted under ``"(other reasons)"``, so a summary
stays small and writable. The first occurrence of a reason and every 100th are logged.
"""

from __future__ import annotations

import logging

__all__ = ["OTHER", "Rejections"]

OTHER = "(other reasons)"


class Rejections:
    def __init__(self, log: logging.Logger, limit: int = 48, who: str = "") -> None:
        self.log = log
        self.limit = limit
        self.who = who
        self.reasons: dict[str, int] = {}
        self.total = 0

    def add(self, reason: str, detail: str = "") -> None:
        self.total += 1
        reason = reason[:120]
        if reason not in self.reasons and len(self.reasons) >= self.limit:
            reason = OTHER
        n = self.reasons[reason] = self.reasons.get(reason, 0) + 1
        if n == 1 or n % 100 == 0:
            self.log.warning("%sdropped a message (%s)%s, %d so far", self.who, reason,
                             f": {detail[:160]}" if detail and detail != reason else "", n)

    def as_dict(self) -> dict[str, int]:
        return dict(self.reasons)
