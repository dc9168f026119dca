"""What `peghole run` keeps resident (issue #20: peak RSS <= 600 MB): the cycle does not load OpenCV (the
2D matcher's library, ~14 MB), and its run folder's figures are freed when the writer returns, not at
a full garbage collection much later (~8 MB per hole)."""

from __future__ import annotations

import gc
import json
import os
import subprocess
import sys
import weakref
from pathlib import Path

import numpy as np
import pytest

from peghole.cell import heap

ROOT = Path(__file__).resolve().parents[1]

REDUCED_RUN = """
import gc, json, sys
from peghole.cell.cycle import run_cycle
from peghole.cell.cycle_config import CycleJob
from peghole.cell.cycle_report import write_run_folder

job = CycleJob(scene={"workpiece": "plate"}, seed=1)
job.scan.n_views = 4
job.camera.width, job.camera.height = 320, 240
job.perception.localize.ransac_iterations = 20000
result = run_cycle(job)
files = write_run_folder(result, sys.argv[1])
from matplotlib.figure import Figure

figures = sum(isinstance(o, Figure) for o in gc.get_objects())  # alive or unreachable, not yet collected
print(json.dumps({"modules": sorted({m.split(".")[0] for m in sys.modules}), "figures": figures,
                  "pngs": sum(f.suffix == ".png" for f in files)}))
"""


@pytest.mark.slow
def test_a_reduced_cycle_loads_no_opencv_and_leaves_no_figures(tmp_path):
    env = os.environ | {"PYTHONPATH": str(ROOT)}
    p = subprocess.run([sys.executable, "-c", REDUCED_RUN, str(tmp_path / "run")], capture_output=True, text=True,
                       env=env, cwd=tmp_path, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["pngs"] >= 2  # the reconstruction and timeline plots (and each hole's) were written
    assert "cv2" not in out["modules"]  # pipeline.localize's one-BLAS-thread helper lives apart from the 2D matcher
    assert not {"torch", "rerun", "ray"} & set(out["modules"])  # the seg, viz and ray extras stay out of the run
    assert out["figures"] == 0  # write_run_folder collected its figures' reference cycles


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


def test_new_objects_only_freezes_the_older_objects_and_gives_them_back():
    class Node:
        pass

    def cyclic_garbage():
        a = Node()
        a.self = a
        return weakref.ref(a)

    enabled = gc.isenabled()
    gc.disable()
    try:
        old = cyclic_garbage()
        with heap.new_objects_only():
            assert old() is None  # collected on the way in
            assert gc.get_freeze_count() > 0
            new = cyclic_garbage()
            heap.release()
            assert new() is None  # made inside: still collected
        assert gc.get_freeze_count() == 0  # the older objects are back in the oldest generation
        gc.freeze()
        frozen = gc.get_freeze_count()
        with heap.new_objects_only():  # someone else's freeze: left as it is
            pass
        assert gc.get_freeze_count() == frozen
    finally:
        gc.unfreeze()
        if enabled:
            gc.enable()
