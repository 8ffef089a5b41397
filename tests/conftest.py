import os

os.environ.setdefault("MPLBACKEND", "Agg")

from hj_envs.cpu import set_threads  # noqa: E402

# The tests use small batches, for which torch's intra-op thread pool only adds latency, and it
# stalls badly when another process holds the second core (seen here: 0.01 ms -> 12 ms per op).
# hj_envs' set_threads (not torch's): the Python entry points (verify, validate, train, ...) then
# keep this count instead of choosing the idle cores as the CLI does (hj_envs.cpu).
set_threads(1)
