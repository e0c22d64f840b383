"""Helpers the benchmarks share: medians of timed calls, the machine's description, JSON output."""

from __future__ import annotations

import json
import platform
import statistics
import time


def median_ms(function, inputs, repeats: int | None = None, clock=time.perf_counter) -> float:
    """Median of ``function(item)`` in milliseconds over ``repeats`` calls (default: one per input),
    the inputs taken in turn. ``clock``: ``time.process_time`` for the process's CPU time."""
    times = []
    for r in range(len(inputs) if repeats is None else repeats):
        item = inputs[r % len(inputs)]
        start = clock()
        function(item)
        times.append(clock() - start)
    return 1e3 * statistics.median(times)


def machine() -> str:
    return (
        f"{platform.processor() or platform.machine()}, {platform.python_implementation()} {platform.python_version()}"
    )


def write_json(path, result: dict) -> None:
    if path:
        with open(path, "w") as handle:
            json.dump(result, handle, indent=2)
