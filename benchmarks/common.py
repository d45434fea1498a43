"""Timing helpers shared by the benchmark scripts: medians over repeats, ratios in one run."""

from __future__ import annotations

import statistics
import time
from typing import Callable


def median_time(fn: Callable[[], object], repeats: int = 5, warmup: int = 1) -> float:
    """Median wall time of ``fn()`` over ``repeats`` runs after ``warmup`` runs."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def attempt(fn: Callable[[], object], repeats: int = 5, warmup: int = 1) -> float | str:
    """``median_time`` or the error message of the first failure (a peer that refuses a model)."""
    try:
        return median_time(fn, repeats, warmup)
    except Exception as e:  # noqa: BLE001 - report whatever the peer raises
        return f"{type(e).__name__}: {str(e).splitlines()[0][:90]}"


def row(label: str, value: float | str, floor: float, floor_name: str, target: str = "") -> str:
    if isinstance(value, str):
        return f"{label:<48} {'error':>9}  {value}"
    return f"{label:<48} {value * 1e3:8.1f}ms  {value / floor:6.2f}× {floor_name}  {target}"
