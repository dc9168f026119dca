"""BLAS on one thread for a block of perception or a cell's whole run (``cycle.run_cycle``,
``insert_job.run_insert``): the products there are small, and OpenBLAS's extra threads cost more than
they give (issue #20); once its pool has started, its idle thread spins beside the 1 kHz loop.

Apart from ``template`` (the 2D matcher, which imports OpenCV) so that ``pipeline.localize`` does not
load OpenCV and its own OpenBLAS (~14 MB resident) for a helper: the arm cycle never matches a template.
"""

from __future__ import annotations

_BLAS: dict[str, object] = {}


def one_blas_thread(scope: str = "perception"):
    """A context manager limiting every BLAS loaded in the process to one thread. Each ``scope``'s
    controller inspects the libraries loaded at its first call: the template matcher has its own
    (``template._one_blas_thread``), taken once OpenCV and its OpenBLAS are loaded."""
    if scope not in _BLAS:
        import scipy.linalg.cython_blas  # noqa: F401  (scipy's own OpenBLAS, the compiled kernels': loaded, so seen)
        from threadpoolctl import ThreadpoolController
        _BLAS[scope] = ThreadpoolController()
    return _BLAS[scope].limit(limits=1, user_api="blas")
