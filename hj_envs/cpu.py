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

MKL promises that much only under conditions (oneMKL developer guide, "Reproducibility
Conditions"): strict mode covers gemm (and symm, hemm, trsm) on its AVX2 and AVX-512 code paths
only (:func:`strict_matmul` says whether this process asked for such a path), and everything else
is reproducible only with a fixed number of threads, ``MKL_DYNAMIC`` and ``OMP_DYNAMIC`` false. MKL's
dynamic mode is on by default and only ``torch.set_num_threads`` turns it off, so
:func:`reproducible_matmul` also sets ``MKL_DYNAMIC=FALSE`` (unless given) and :func:`set_threads`
always calls ``torch.set_num_threads`` the first time, even when the count is torch's default
already. (Before, ``set_threads(2)`` on a 2-core machine skipped that call, and that one process of
a run ran with MKL's dynamic threads: ``MKL_VERBOSE=1`` printed ``Dyn:1`` for it, ``Dyn:0`` for
the 1-thread processes it was compared with.)

The Python entry points (``verify``, ``validate``, ``audit``, ``train``, ``certify_episodes``,
``refine``, ``certify_final``) choose their threads the way the CLI does (:func:`with_threads`:
the call runs under :func:`use_threads`, which restores the caller's torch thread count
afterwards). Their ``threads`` argument: a positive number is taken as it is, ``0`` is auto, and
``None`` (the default) is auto too, except that it keeps the current count inside another such
call (one choice for a whole refinement) and after this process chose a count with
:func:`set_threads` (the CLI's ``--threads``, or a script's or the test suite's own choice).
"""

from __future__ import annotations

import contextlib
import functools
import inspect
import os
import time
from collections.abc import Callable, Iterator

__all__ = ["auto_threads", "available_cores", "idle_cores", "reproducible_matmul",
           "resolve_threads", "set_threads", "strict_matmul", "use_threads", "with_threads"]

_pinned = False  # torch.set_num_threads has been called from here in this process
_chosen = False  # set_threads was called: threads=None keeps torch's count
_depth = 0  # use_threads blocks open now: threads=None inside one keeps its count


def reproducible_matmul() -> None:
    """Ask MKL for thread-count-independent results and a fixed thread count (module docstring)."""
    os.environ.setdefault("MKL_CBWR", "AUTO,STRICT")
    os.environ.setdefault("MKL_DYNAMIC", "FALSE")


def strict_matmul() -> bool:
    """Whether this process asked MKL for strict reproducibility on a code path that has it
    (``MKL_CBWR`` with ``STRICT`` and the branch ``AUTO``, ``AVX2`` or ``AVX512...``): then gemm
    gives the same bits with any thread count; otherwise only with the same thread count."""
    parts = [p.strip().upper() for p in os.environ.get("MKL_CBWR", "").split(",")]
    return "STRICT" in parts and (parts[0] in ("AUTO", "AVX2") or parts[0].startswith("AVX512"))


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


def _check_threads(threads, what: str) -> int:
    if isinstance(threads, bool) or int(threads) != threads:
        raise ValueError(f"{what} must be an integer >= 0 (0: auto), got {threads!r}")
    if int(threads) < 0:
        raise ValueError(f"{what} must be >= 0 (0: auto), got {threads}")
    return int(threads)


def resolve_threads(threads: int | None) -> int:
    """``threads`` if positive; ``0`` or None: :func:`auto_threads`. Negative or not an integer:
    ``ValueError``."""
    n = 0 if threads is None else _check_threads(threads, "threads")
    return auto_threads() if n == 0 else n


def _apply(n: int) -> int:
    """``torch.set_num_threads(n)`` unless already so; the first time in a process always (it also
    turns MKL's dynamic threads off, see the module docstring)."""
    global _pinned
    import torch

    if not _pinned or torch.get_num_threads() != n:
        torch.set_num_threads(n)
        _pinned = True
    return n


def set_threads(threads: int | None) -> int:
    """Set torch's intra-op threads to :func:`resolve_threads` ``(threads)`` for the rest of the
    process (the CLI's ``--threads``); returns the count. Afterwards ``threads=None`` of the Python
    entry points keeps this count instead of choosing again (module docstring)."""
    global _chosen
    n = _apply(resolve_threads(threads))
    _chosen = True
    return n


@contextlib.contextmanager
def use_threads(threads: int | None = None) -> Iterator[int]:
    """``with use_threads(threads) as n:`` runs the block on ``n`` torch threads and restores the
    caller's count afterwards, also when the block raises.

    ``threads``: positive: that many; ``0``: :func:`auto_threads`; ``None``: the current count
    inside another :func:`use_threads` block or after :func:`set_threads`, else auto.
    """
    global _depth
    import torch

    before = torch.get_num_threads()
    if threads is None and (_depth > 0 or _chosen):
        n = _apply(before)
    else:
        n = _apply(resolve_threads(threads))
    _depth += 1
    try:
        yield n
    finally:
        _depth -= 1
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)


def with_threads(fn: Callable) -> Callable:
    """Decorator of an entry point with a keyword-only parameter ``threads: int | None = None``:
    each call runs under :func:`use_threads` ``(threads)`` (the function itself ignores it)."""
    param = inspect.signature(fn).parameters.get("threads")
    if param is None or param.kind is not inspect.Parameter.KEYWORD_ONLY:
        raise TypeError(f"{fn.__qualname__} needs a keyword-only parameter threads")
    default = param.default

    @functools.wraps(fn)
    def run(*args, **kwargs):
        with use_threads(kwargs.get("threads", default)):
            return fn(*args, **kwargs)

    return run
