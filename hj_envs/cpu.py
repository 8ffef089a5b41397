"""CPU threads that stay fast on a shared machine.

torch's default is one intra-op thread per core. On a machine where another process keeps a core
busy, a parallel region waits at its barrier for the thread the scheduler preempted, and every
small matmul of a rollout or a training step pays a time slice for it: measured here (2 cores, one
competing busy process, ``benchmarks/results/threads_under_load.json``) verification ran many
times slower with the default threads than with one. :func:`auto_threads` therefore counts the
cores that are idle *now* (from ``/proc/stat`` over a short window) and uses only those.

``threads = 0`` everywhere in this project means "auto" (:func:`resolve_threads`); a positive
number is taken as it is.

Thread count and numbers: MKL's gemm splits a long inner dimension (a weight gradient sums over
the batch) between threads, so by default its result depends on the thread count.
:func:`reproducible_matmul` (called when ``hj_envs`` is imported) selects MKL's strict conditional
numerical reproducibility (``MKL_CBWR=AUTO,STRICT``), under which gemm gives the same bits for any
thread count (measured here: no loss of speed); with the ordered reductions of
:mod:`training.losses` a training run then gives bit-identical weights with 1 or 2 threads, and a
run resumed with another ``--threads`` matches an uninterrupted one. It takes effect only if MKL
has not run a gemm yet in the process (and an explicit ``MKL_CBWR`` is left as it is).
"""

from __future__ import annotations

import os
import time

__all__ = ["auto_threads", "available_cores", "idle_cores", "reproducible_matmul",
           "resolve_threads", "set_threads"]


def reproducible_matmul() -> None:
    """Ask MKL for thread-count-independent results (see the module docstring)."""
    os.environ.setdefault("MKL_CBWR", "AUTO,STRICT")


def available_cores() -> int:
    """Cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def _cpu_times() -> tuple[float, float] | None:
    """``(busy, total)`` jiffies of all CPUs from ``/proc/stat`` (None where unavailable)."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
    except OSError:
        return None
    if not fields or fields[0] != "cpu":
        return None
    vals = [float(v) for v in fields[1:]]
    idle = vals[3] + (vals[4] if len(vals) > 4 else 0.0)  # idle + iowait
    return sum(vals) - idle, sum(vals)


def idle_cores(window_s: float = 0.2) -> float | None:
    """How many cores were idle, on average, over the next ``window_s`` seconds (None where
    ``/proc/stat`` is unavailable). This process is idle meanwhile, so it does not count itself."""
    a = _cpu_times()
    if a is None:
        return None
    time.sleep(window_s)
    b = _cpu_times()
    if b is None or b[1] <= a[1]:
        return None
    busy_fraction = (b[0] - a[0]) / (b[1] - a[1])
    n = os.cpu_count() or 1
    return max(0.0, (1.0 - busy_fraction) * n)


def auto_threads(window_s: float = 0.2) -> int:
    """Threads to use now: the idle cores rounded to the nearest integer, at least 1 and at most
    :func:`available_cores` (all of them where the load cannot be read)."""
    cores = available_cores()
    idle = idle_cores(window_s)
    if idle is None:
        return cores
    return int(min(cores, max(1, round(idle))))


def resolve_threads(threads: int | None) -> int:
    """``threads`` if positive; ``0`` or None: :func:`auto_threads`. Negative: ``ValueError``."""
    if threads is None or int(threads) == 0:
        return auto_threads()
    if int(threads) < 0:
        raise ValueError(f"threads must be >= 0 (0: auto), got {threads}")
    return int(threads)


def set_threads(threads: int | None) -> int:
    """Set torch's intra-op threads to :func:`resolve_threads` ``(threads)``; returns the count."""
    import torch

    n = resolve_threads(threads)
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    return n
