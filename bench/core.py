"""The result record and registry shared by every benchmark module."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class Result:
    """One figure; ``ratio`` = value / limit, so figures compare across machines."""

    name: str
    value: float
    unit: str
    limit: float
    command: str  # the command that reproduces it
    note: str = ""

    @property
    def ratio(self) -> float:
        return self.value / self.limit if self.limit else math.nan

    def as_json(self) -> dict:
        return {"name": self.name, "value": self.value, "unit": self.unit, "limit": self.limit,
                "ratio": self.ratio, "command": self.command, "note": self.note}


BenchFn = Callable[[], list[Result]]
REGISTRY: dict[str, BenchFn] = {}


def bench(name: str) -> Callable[[BenchFn], BenchFn]:
    """Register a benchmark group under ``name`` (selectable with ``python -m bench.run NAME``)."""

    def wrap(fn: BenchFn) -> BenchFn:
        REGISTRY[name] = fn
        return fn

    return wrap


def percentile(values: list[float], q: float) -> float:
    """Nearest-rank percentile (q in 0..100) of a non-empty list."""
    ordered = sorted(values)
    rank = max(1, math.ceil(q / 100 * len(ordered)))
    return ordered[rank - 1]
