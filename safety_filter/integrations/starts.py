"""Where an episode starts, relative to the certified set.

A filter can only keep its promise from inside the set its certificate covers: avoid
``{x : V(x, T) > delta}``, reach ``{x : V(x, T) < delta}`` (``delta`` the certificate's level). A
reach task whose start distribution is mostly outside the certified reach set fails most episodes
with or without a filter, so its failures say nothing about the filter. These helpers sample
starts inside the certified set and classify starts, so episode statistics can be reported for
certified starts and for the others separately.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from safety_filter.filtering.levels import delta_from_certificate
from safety_filter.verification.sampling import level_mask, sample_level_set

__all__ = ["in_certified_set", "sample_certified_starts"]


def in_certified_set(value_function, certificate: Any, states: np.ndarray) -> np.ndarray:
    """``[B, n] -> [B]`` bool: whether each state lies in the certificate's recovered set
    (``V(x, T)`` against the certified ``delta``; the certificate is checked as the filter
    checks it)."""
    delta = delta_from_certificate(certificate, value_function)
    x = torch.as_tensor(np.asarray(states, dtype=np.float32).reshape(-1,
                                                                    value_function.system.state_dim))
    with torch.no_grad():
        v = value_function.value(x, float(value_function.system.horizon))
    return level_mask(v, delta, value_function.system.mode).numpy()


def sample_certified_starts(value_function, certificate: Any, n: int, seed: int = 0
                            ) -> np.ndarray:
    """``n`` states uniform on the certified set (rejection sampling on the domain): ``[n, dim]``
    float64."""
    delta = delta_from_certificate(certificate, value_function)
    gen = torch.Generator().manual_seed(int(seed))
    x, _, _, _ = sample_level_set(value_function, int(n), delta, gen, torch.float32, "cpu")
    return x.double().numpy()
