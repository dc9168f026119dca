"""BLAS on one thread for a block of perception: the products there are small, and OpenBLAS's extra
threads cost more than they give on a loaded machine (issue #20).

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
        from threadpoolctl import ThreadpoolController
        _BLAS[scope] = ThreadpoolController()
    return _BLAS[scope].limit(limits=1, user_api="blas")
