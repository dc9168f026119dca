"""BLAS on one thread for a block of perception: the products there are small, and OpenBLAS's extra
threads cost more than they give on a loaded machine (issue #20).

Apart from ``template`` (the 2D matcher, which imports OpenCV) so that ``pipeline.localize`` does not
load OpenCV and its own OpenBLAS (~14 MB resident) for a helper: the arm cycle never matches a template.
"""

from __future__ import annotations

_BLAS = None


def one_blas_thread():
    """A context manager limiting every BLAS loaded in the process to one thread. The controller
    inspects the loaded libraries once, at the first call (as ``template._one_blas_thread``)."""
    global _BLAS
    if _BLAS is None:
        from threadpoolctl import ThreadpoolController
        _BLAS = ThreadpoolController()
    return _BLAS.limit(limits=1, user_api="blas")
