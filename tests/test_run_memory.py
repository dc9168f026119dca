"""What `peghole run` keeps resident (issue #20: peak RSS <= 600 MB): ``cell.heap.release`` at the
cycle's phase boundaries."""

from __future__ import annotations

import gc
import weakref

import numpy as np

from peghole.cell import heap


def test_release_collects_cycles_and_a_trim_alone_does_not():
    class Node:
        pass

    def cyclic_garbage():
        a = Node()
        a.self, a.data = a, np.ones(1 << 16)
        return weakref.ref(a)

    enabled = gc.isenabled()
    gc.disable()  # no automatic collection between the steps
    try:
        ref = cyclic_garbage()
        heap.release(collect=False)
        assert ref() is not None  # a trim frees nothing that is still allocated
        heap.release()
        assert ref() is None
    finally:
        if enabled:
            gc.enable()
