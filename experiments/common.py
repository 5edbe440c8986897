"""Shared by the benchmark scripts: timing and reporting."""

from __future__ import annotations

import json
import time

import jax
import numpy as np


def median_seconds(fn, *args, repeats: int) -> float:
    """Median wall seconds of fn(*args) over `repeats` calls, each waited for with
    block_until_ready (compile first, outside the timing)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def report(title: str, rows, result: dict, as_json: bool) -> None:
    """Print a table of (name, value) rows under `title`; then `result` as one JSON line."""
    width = max(len(name) for name, _ in rows)
    print(title)
    for name, value in rows:
        print(f"{name:<{width}}  {value:10.2f}")
    if as_json:
        print(json.dumps(result))
