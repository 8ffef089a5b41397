"""Float tolerances for comparisons that cross batch sizes, thread counts or CPUs.

No BLAS promises bit-equal results across those: a float32 gemm blocked for a batch of 64 sums
its products in another order than the same gemm on one row (or on another CPU's kernels), and
the two results differ by a few units in the last place. What the library does promise, and the
tests check exactly, is the same bits for the same batch in the same process, and the same
*decisions* (applied actions, active flags, counts) everywhere they are not on a knife's edge.

A network value ``V(x, tau) = l(x) + tau a N(e)`` is formed in float32 from terms of the size of
the value scale ``s`` (``|l|`` and ``|tau a N|`` are of order ``max |V|``; at the boundary ``V`` is
0 while its terms are not), so a reordered reduction moves it by a few float32 ulps of ``s``,
never by a few ulps of ``|V|``. The tolerance is therefore absolute:

    |V_a - V_b| <= VALUE_ULPS * 2**-23 * max(1, s).

``2**-23`` is one float32 ulp in ``[1, 2)``. Measured here (AMD EPYC, AVX2, MKL): batch 1 against
batch 64/256 differs by at most 1.25 ulps (Dubins3D) and 2.5 ulps (the 9-D model) of 1;
``VALUE_ULPS = 8`` (about 1e-6 at scale 1) leaves room for other kernels and stays far below
what the comparisons exist to catch (another margin, plan, state or model).
"""

from __future__ import annotations

FLOAT32_ULP = 2.0 ** -23
VALUE_ULPS = 8


def value_tolerance(scale: float = 1.0) -> float:
    """Largest admissible ``|V_a - V_b|`` for float32 values of magnitude up to ``scale``."""
    return VALUE_ULPS * FLOAT32_ULP * max(1.0, float(scale))

