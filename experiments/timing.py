"""Wall-clock timing for the experiments: one warm-up (compile) call, then the median of repeats."""

from __future__ import annotations

import statistics
import time


def timed(fn, repeats: int) -> dict:
    """Time ``fn()`` (blocking on its result): first call, median of ``repeats`` more, their list, compile estimate."""
    import jax  # not at import: a script sets its host devices before JAX starts

    start = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - start
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        runs.append(time.perf_counter() - start)
    median = statistics.median(runs)
    return {"first_s": first, "median_s": median, "runs_s": runs, "compile_s": max(first - median, 0.0)}
