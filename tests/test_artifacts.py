"""The hard world's D435 artifacts (issue #18): each pure function on a depth image with a known
answer, the config's profile and overrides, and the scan's tilted table."""

from __future__ import annotations

import numpy as np
import pytest

from peghole.config import LocalizeJob, WorldConfig
from peghole.sensors.artifacts import (
    D435Artifacts,
    apply_artifacts,
    bias_offset_px,
    blob_dropouts,
    disparity_offset,
    dropout_probability,
    flying_pixels,
    ir_shadow,
    temporal_noise,
)

F_PX, B_M = 337.0, 0.05  # the localize camera's focal length (640 px, 87 deg) and the D435 baseline


def step_scene(h: int = 60, w: int = 80, near: float = 0.45, far: float = 0.55, u0: int = 40) -> np.ndarray:
    """A box face at ``near`` for columns >= u0 in front of a wall at ``far``."""
    z = np.full((h, w), far)
    z[:, u0:] = near
    return z


def test_flying_pixels_lie_between_the_depths_and_only_near_the_edge():
    z = step_scene()
    out = flying_pixels(z, 0.01, 2, 1.0, np.random.default_rng(0))
    changed = np.argwhere(np.abs(out - z) > 1e-12)
    assert len(changed) > 0
    # only within 2 px of the edge between columns 39 and 40
    assert changed[:, 1].min() >= 38 and changed[:, 1].max() <= 41
    mixed = out[np.abs(out - z) > 1e-12]
    assert mixed.min() >= 0.45 and mixed.max() <= 0.55
    # pixels far from the edge are untouched, and probability 0 changes nothing
    assert np.array_equal(out[:, :37], z[:, :37]) and np.array_equal(out[:, 43:], z[:, 43:])
    assert np.array_equal(flying_pixels(z, 0.01, 2, 0.0, np.random.default_rng(0)), z)


def test_ir_shadow_lies_left_of_the_nearer_surface_and_is_as_wide_as_the_disparity_jump():
    z = step_scene()
    mask = ir_shadow(z, F_PX, B_M)
    cols = np.unique(np.argwhere(mask)[:, 1])
    # the right imager (+x) cannot see the wall just left of the near face: f B (1/0.45 - 1/0.55) = 6.8 px
    width = F_PX * B_M * (1 / 0.45 - 1 / 0.55)
    assert cols.max() == 39 and cols.min() >= 40 - np.ceil(width) and len(cols) == pytest.approx(width, abs=1)
    # nothing is hidden on the other side, nor in a scene with the near face on the left
    assert not mask[:, 40:].any()
    flipped = ir_shadow(z[:, ::-1].copy(), F_PX, B_M)
    assert not flipped.any()


def test_bias_grows_with_the_square_of_the_distance():
    off = bias_offset_px(0.003, F_PX, B_M)
    z = np.array([[0.5, 1.0, 2.0]])
    dz = disparity_offset(z, F_PX, B_M, off) - z
    assert dz[0, 1] == pytest.approx(0.003, rel=1e-9)  # exactly the configured 3 mm at 1 m
    assert dz[0, 0] == pytest.approx(0.003 * 0.25, rel=0.01)  # z^2: 0.75 mm at 0.5 m
    assert dz[0, 2] == pytest.approx(0.003 * 4, rel=0.02)  # and 12 mm at 2 m
    assert disparity_offset(np.zeros((1, 2)), F_PX, B_M, off).max() == 0.0  # no return stays none


def test_temporal_noise_has_the_configured_size_and_changes_each_frame():
    z = np.full((120, 160), 0.5)
    rng = np.random.default_rng(1)
    a = temporal_noise(z, F_PX, B_M, 0.05, 4.0, 0.0, rng)
    b = temporal_noise(z, F_PX, B_M, 0.05, 4.0, 0.0, rng)
    sigma_z = 0.5 ** 2 * 0.05 / (F_PX * B_M)  # 0.74 mm
    assert (a - z).std() == pytest.approx(sigma_z, rel=0.05)
    assert np.corrcoef((a - z).ravel(), (b - z).ravel())[0, 1] < 0.2  # a new draw per frame
    # spatially correlated: neighbours share their error (white noise would give ~0)
    d = a - z
    assert np.corrcoef(d[:, :-1].ravel(), d[:, 1:].ravel())[0, 1] > 0.8


def test_dropouts_follow_the_incidence_and_come_in_blobs():
    art = D435Artifacts()
    cos = np.array([1.0, 0.9, np.cos(np.radians(45)), np.cos(np.radians(70)), 0.0])
    p = dropout_probability(cos, art)
    assert p[0] == art.specular_prob and p[1] == 0.0 and p[2] == pytest.approx(0.0, abs=1e-9)
    assert 0 < p[3] < art.dark_prob and p[4] == pytest.approx(art.dark_prob)
    mask = blob_dropouts(np.full((200, 200), 0.3), 3.0, np.random.default_rng(2))
    assert mask.mean() == pytest.approx(0.3, abs=0.06)
    # clustered: a dropped pixel's neighbour drops far more often than the 30 % base rate
    assert (mask[:, 1:] & mask[:, :-1]).sum() / mask[:, :-1].sum() > 0.7


def test_world_profile_switches_and_overrides():
    nominal, hard = WorldConfig(), WorldConfig(profile="hard")
    assert not nominal.camera_artifacts().any() and nominal.table_tilt_deg() == 0.0
    a = hard.camera_artifacts()
    assert a.flying_pixels and a.ir_shadow and a.depth_bias and a.temporal_noise and a.dropouts
    assert hard.table_tilt_deg() == 1.0 and hard.part_tilt_deg() == 0.5
    one = WorldConfig(profile="hard", camera=D435Artifacts(ir_shadow=False), table_tilt=False)
    assert not one.camera_artifacts().ir_shadow and one.camera_artifacts().flying_pixels and one.table_tilt_deg() == 0
    only = WorldConfig(camera=D435Artifacts(depth_bias=True))
    assert only.camera_artifacts().depth_bias and not only.camera_artifacts().dropouts
    from peghole.cell.registry import load

    job = load("localize").configure(options={"--world": "hard"})
    assert isinstance(job, LocalizeJob) and job.world.profile == "hard"


def test_apply_artifacts_composes_the_switched_effects_only():
    z = step_scene()
    cos = np.full(z.shape, 0.9)
    off = apply_artifacts(z, cos, F_PX, D435Artifacts().resolved(False), np.random.default_rng(3))
    assert np.array_equal(off, z)
    shadow_only = apply_artifacts(z, cos, F_PX, D435Artifacts(ir_shadow=True).resolved(False), np.random.default_rng(3))
    assert np.array_equal(shadow_only == 0, ir_shadow(z, F_PX, B_M))
    hard = apply_artifacts(z, cos, F_PX, D435Artifacts().resolved(True), np.random.default_rng(3))
    assert (hard == 0).sum() >= (shadow_only == 0).sum() and np.abs(hard[hard > 0] - z[hard > 0]).max() < 0.11


def test_hard_world_scan_tilts_the_table_and_keeps_the_nominal_draws():
    from peghole.cad import load_workpiece
    from peghole.sim.scan import simulate_scan

    wp = load_workpiece("plate")
    job = LocalizeJob()
    job.camera.width, job.camera.height, job.scan.n_views = 160, 120, 2
    a = simulate_scan(wp, job.scene, job.camera, job.scan, np.random.default_rng(5))
    b = simulate_scan(wp, job.scene, job.camera, job.scan, np.random.default_rng(5), world=WorldConfig())
    assert np.array_equal(a.views[0].depth, b.views[0].depth) and a.T_base_table is None
    h = simulate_scan(wp, job.scene, job.camera, job.scan, np.random.default_rng(5),
                      world=WorldConfig(table_tilt=True, part_tilt=True))
    tilt = np.degrees(np.arccos(h.T_base_table[2, 2]))
    part_tilt = np.degrees(np.arccos(np.clip(h.T_base_part_true[2, 2] * np.sign(a.T_base_part_true[2, 2]), -1, 1)))
    assert 0 < tilt <= 1.0 and part_tilt <= 1.5 + 1e-9 and not np.allclose(h.T_base_part_true, a.T_base_part_true)


def test_the_table_plane_fitted_from_the_scan_recovers_its_tilt():
    from peghole.cad import load_workpiece
    from peghole.perception.preprocess import check_view, fit_scan_table, level_on_table
    from peghole.sim.scan import simulate_scan

    job = LocalizeJob()
    job.camera.width, job.camera.height, job.scan.n_views = 320, 240, 4
    world = WorldConfig(table_tilt=True, table_tilt_max_deg=2.0)
    scan = simulate_scan(load_workpiece("plate"), job.scene, job.camera, job.scan, np.random.default_rng(7),
                         world=world)
    n_true = scan.T_base_table[:3, 2]
    pp = job.perception.preprocess
    p_cams = [check_view(v, i) for i, v in enumerate(scan.views)]
    plane = fit_scan_table(scan.views, p_cams, 0.0, pp)
    n_fit = np.array([-plane[0], -plane[1], 1.0]) / np.linalg.norm([plane[0], plane[1], 1.0])
    tilt_true = np.degrees(np.arccos(n_true[2]))
    # the true tilt is 0.3-2 deg; the fit is within 0.1 deg of it (per-view pose errors 0.15 deg RMS average out)
    assert tilt_true > 0.3 and np.degrees(np.arccos(np.clip(n_fit @ n_true, -1, 1))) < 0.1
    # the plane's height under the nominal place within 1 mm of the truth
    x, y = scan.T_base_part_nominal[:2, 3]
    z_true = scan.T_base_table[2, 3] - (n_true[0] * (x - scan.T_base_table[0, 3]) + n_true[1] * (y - scan.T_base_table[1, 3])) / n_true[2]
    assert plane[0] * x + plane[1] * y + plane[2] == pytest.approx(z_true, abs=1e-3)
    # levelled onto the fitted plane a view keeps the tilt; levelled onto z = 0 it takes the table's tilt on
    T_fit, _ = level_on_table(scan.views[0], 0.0, pp, 0, p_cams[0], plane)
    T_known, lev = level_on_table(scan.views[0], 0.0, pp, 0, p_cams[0])
    T_true = scan.T_base_cam_true[0]
    err = lambda T: np.degrees(np.arccos(np.clip((np.trace(T[:3, :3].T @ T_true[:3, :3]) - 1) / 2, -1, 1)))  # noqa: E731
    assert err(T_fit) < 0.35 and err(T_known) > tilt_true - 0.35
