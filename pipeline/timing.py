"""Per-stage wall-clock timing for the pipeline (``perf_counter``, milliseconds)."""

from __future__ import annotations

import time
from contextlib import contextmanager


class StageTimer:
    """Accumulates the time of named stages; ``ms`` maps stage name to milliseconds."""

    def __init__(self) -> None:
        self.ms: dict[str, float] = {}
        self._t0 = time.perf_counter()

    @contextmanager
    def stage(self, name: str):
        t = time.perf_counter()
        try:
            yield
        finally:
            self.ms[name] = self.ms.get(name, 0.0) + (time.perf_counter() - t) * 1e3

    def total(self) -> dict[str, float]:
        """The stage times plus ``total`` since the timer was made."""
        return {**self.ms, "total": (time.perf_counter() - self._t0) * 1e3}
