import os

os.environ.setdefault("MPLBACKEND", "Agg")

import torch  # noqa: E402

# The tests use small batches, for which torch's intra-op thread pool only adds latency, and it
# stalls badly when another process holds the second core (seen here: 0.01 ms -> 12 ms per op).
torch.set_num_threads(1)
