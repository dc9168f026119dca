"""Frames averaged per capture (peghole.sensors.artifacts.captured, scan.frames_per_view)."""

import numpy as np

from peghole.config import CameraConfig
from peghole.sensors.artifacts import D435Artifacts, captured


def test_averaged_frames_cut_the_noise_by_the_square_root_and_one_frame_is_unchanged():
    cam, depth = CameraConfig(), np.full((120, 160), 0.5)
    cos = np.ones_like(depth)
    noisy = lambda g: (lambda z: cam.noisy(z, cos, 550.0, g))  # noqa: E731
    one = captured(depth, cos, 550.0, D435Artifacts(), np.random.default_rng(3), noisy(np.random.default_rng(3)), 1)
    assert np.array_equal(one, cam.noisy(depth, cos, 550.0, np.random.default_rng(3)))
    s1 = np.std(one[one > 0] - 0.5)
    g = np.random.default_rng(4)
    four = captured(depth, cos, 550.0, D435Artifacts(), g, noisy(g), 4)
    assert 0.45 < np.std(four[four > 0] - 0.5) / s1 < 0.55 and s1 > 1e-4
    assert (four > 0).mean() >= (one > 0).mean()  # a pixel returns where any frame did
