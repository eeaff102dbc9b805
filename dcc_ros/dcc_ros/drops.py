"""Accounting of dropped messages."""

from __future__ import annotations

from collections import Counter


class DropCounter:
    """Counts dropped messages by kind and logs each kind once (then only the count grows)."""

    def __init__(self, logger) -> None:  # noqa: ANN001 - an rclpy RcutilsLogger
        self.counts: Counter[str] = Counter()
        self._logger = logger

    def drop(self, kind: str, detail: str) -> None:
        self.counts[kind] += 1
        if self.counts[kind] == 1:
            self._logger.warning(f"dropping {kind} message ({detail}); further drops of this kind are counted")

    def total(self) -> int:
        return sum(self.counts.values())
