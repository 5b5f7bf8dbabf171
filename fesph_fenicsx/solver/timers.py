"""Wall time and call count per stage of a run (rank-local)."""

from __future__ import annotations

import time
from collections.abc import Mapping
from types import MappingProxyType


class StageTimers:
    """Wall time and call count per stage (rank-local).

    ``with timers("name"):`` times a block. Each stage is one reused object that adds to
    its own two numbers (a stage must not be nested in itself); :attr:`seconds` and
    :attr:`calls` are dicts made from them on request."""

    def __init__(self) -> None:
        self._stages: dict[str, _Stage] = {}

    def __call__(self, name: str) -> _Stage:
        stage = self._stages.get(name)
        if stage is None:
            stage = self._stages[name] = _Stage()
        return stage

    def add(self, name: str, seconds: float, calls: int = 1) -> None:
        """Book time measured elsewhere (e.g. inside a call) to a stage."""
        stage = self(name)
        stage.seconds += seconds
        stage.calls += calls

    @property
    def seconds(self) -> Mapping[str, float]:
        """Seconds per stage so far (a read-only snapshot: book time with :meth:`add`)."""
        return MappingProxyType({k: st.seconds for k, st in self._stages.items()})

    @property
    def calls(self) -> Mapping[str, int]:
        """Calls per stage so far (a read-only snapshot)."""
        return MappingProxyType({k: st.calls for k, st in self._stages.items()})

    def table(self, wall: float | None = None) -> str:
        """Stages by time. The share is of ``wall`` (the run's wall time, s) if given, else of
        the sum over stages; stages nest (``neighbours`` and part of ``ghosts`` are inside
        ``sph_rates``), so the shares of a sum count those twice."""
        seconds, calls = self.seconds, self.calls
        total = (wall if wall else sum(seconds.values())) or 1.0
        rows = [f"{'stage':<16}{'calls':>10}{'seconds':>12}"
                f"{'of wall' if wall else 'of sum':>9}"]
        for k in sorted(seconds, key=seconds.get, reverse=True):
            rows.append(f"{k:<16}{calls[k]:>10}{seconds[k]:>12.4f}"
                        f"{100 * seconds[k] / total:>8.1f}%")
        return "\n".join(rows)


class _Stage:
    __slots__ = ("calls", "seconds", "t0")

    def __init__(self) -> None:
        self.seconds, self.calls, self.t0 = 0.0, 0, 0.0

    def __enter__(self):
        self.t0 = time.perf_counter()

    def __exit__(self, *exc):
        self.seconds += time.perf_counter() - self.t0
        self.calls += 1
        return False
