"""One BLAS thread for everything a run computes.

OpenBLAS splits a matrix product or an eigen-decomposition differently with one thread than
with two, and the last bits of the result change with the split (the reconstructor's
pseudo-inverse differs by ~1e-19 between 1 and 2 threads). A closed loop amplifies such
differences into per-cent differences of its couplings, so a run, and every cached artefact
(KL basis, calibration, PIAAN coupling tables), is computed with one BLAS thread whoever calls
it: a test process, a notebook or a sweep worker get the same bits, and a cache entry does not
depend on which process wrote it first.
"""
from __future__ import annotations

from threadpoolctl import threadpool_limits


def one_blas_thread() -> threadpool_limits:
    """Context manager limiting BLAS (and OpenMP) to one thread; the previous limits come back on exit."""
    return threadpool_limits(limits=1)
