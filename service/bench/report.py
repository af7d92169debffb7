"""Shared output of every benchmark: a plain table on stdout and the same figures as JSON."""

from __future__ import annotations

import json
import platform
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np


def percentile_ms(samples_s: Sequence[float], q: float) -> float:
    """The q-th percentile of durations given in seconds, in milliseconds."""
    return (
        float(np.percentile(np.asarray(samples_s, dtype=np.float64) * 1000.0, q))
        if samples_s
        else float("nan")
    )


def speed_probe_s(steps: int = 10**7, sort_n: int = 2_000_000) -> dict[str, float]:
    """How fast this machine runs at the moment: seconds of a pure-Python loop and of a numpy sort.

    A shared machine's speed drifts (by up to 2x within minutes on the development machine), and not evenly:
    the loop stays in the core's caches, the sort of ``sort_n`` int64 needs memory bandwidth, as the mapper's
    array work does. A benchmark records both beside its figures: runs are comparable at similar probes only.
    """

    def loop() -> None:
        for _ in range(steps):
            pass

    keys = np.random.default_rng(0).integers(0, 1 << 62, sort_n)
    out = {}
    for name, work in (("python_loop_s", loop), ("numpy_sort_s", lambda: np.sort(keys))):
        t = time.perf_counter()
        work()
        out[name] = time.perf_counter() - t
    return out


def print_table(title: str, headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    """Print an aligned text table."""
    cells = [[_fmt(c) for c in row] for row in rows]
    widths = [max(len(h), *(len(r[i]) for r in cells)) if cells else len(h) for i, h in enumerate(headers)]
    print(title)
    print("  ".join(h.ljust(w) for h, w in zip(headers, widths, strict=True)))
    print("  ".join("-" * w for w in widths))
    for r in cells:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)))


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)


def write_json(path: Path | None, name: str, figures: dict[str, Any]) -> None:
    """Write ``figures`` with a small header (benchmark name, time, machine) to ``path`` when given."""
    if path is None:
        return
    payload = {
        "benchmark": name,
        "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {"python": platform.python_version(), "processor": platform.processor(), "cpus": _cpus()},
        "figures": figures,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=2, default=float) + "\n")


def _cpus() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
