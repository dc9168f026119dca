"""Template matching: a rotated, brightened object at a known sub-pixel position; a missing object."""

import time

import cv2
import numpy as np
import pytest

from peghole.perception.template import (Match, MatchConfig, TemplateAmbiguous, TemplateNotFound, learn_template,
                                        match_all, match_template)

SS = 8  # super-sampling of the synthetic drawing


def keyed_outline(r_px: float, angle_deg: float, key: bool = True) -> np.ndarray:
    """(N, 2) outline of a round part with a key along its +x (or none), turned CCW on screen (v down)."""
    if not key:
        th = np.radians(np.linspace(0, 360, 120, endpoint=False))
        return np.column_stack([r_px * np.cos(th), r_px * np.sin(th)])
    th = np.radians(np.linspace(12, 348, 80))
    pts = [np.column_stack([r_px * np.cos(th), r_px * np.sin(th)])]
    key = np.array([[r_px * 0.97, r_px * 0.2], [r_px * 1.35, r_px * 0.2], [r_px * 1.35, -r_px * 0.2], [r_px * 0.97, -r_px * 0.2]])
    pts = np.vstack([pts[0], key[::-1]])
    a = -np.radians(angle_deg)  # CCW on screen with v down
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return pts @ R.T


def draw(centre, angle_deg, size=(320, 240), r_px=18.0, gain=1.0, offset=0.0, noise=2.0, rng=None, extra=None):
    W, H = size
    canvas = np.full((H * SS, W * SS), 60, np.uint8)
    for c, a, *k in [(centre, angle_deg)] + list(extra or []):
        if c is None:
            continue
        pts = (keyed_outline(r_px, a, *k) + np.asarray(c)) * SS + (SS - 1) / 2.0  # pixel centres at integers
        cv2.fillPoly(canvas, [np.rint(pts * 16).astype(np.int32)], 200, lineType=cv2.LINE_8, shift=4)
    img = cv2.resize(canvas.astype(np.float32), (W, H), interpolation=cv2.INTER_AREA)
    img = cv2.GaussianBlur(img, (0, 0), 0.6)
    rng = rng or np.random.default_rng(0)
    img = gain * img + offset + rng.normal(0, noise, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def template():
    rng = np.random.default_rng(1)
    imgs = [draw((160.0, 120.0), 0.0, gain=g, rng=rng) for g in (0.8, 1.0, 1.2)]
    return learn_template("keyed", imgs, [(160.0, 120.0)] * 3, half_px=26, period_deg=360.0)


def test_rotated_brightened_subpixel(template):
    rng = np.random.default_rng(7)
    errs, aerrs, times = [], [], []
    for k in range(6):
        c = np.array([rng.uniform(60, 260), rng.uniform(60, 180)])
        a = rng.uniform(0, 360)
        img = draw(c, a, gain=rng.uniform(1.1, 1.3), offset=rng.uniform(-30, 20), rng=rng)
        t0 = time.perf_counter()
        m = match_template(img, template)
        times.append(time.perf_counter() - t0)
        errs.append(np.linalg.norm(m.centre_px - c))
        aerrs.append(abs((m.angle_deg - a + 180) % 360 - 180))
        assert m.score > 0.9
    assert max(errs) < 0.3, errs
    assert max(aerrs) < 0.3, aerrs


def test_missing_object_is_not_found_with_best_score(template):
    img = draw(None, 0.0)
    with pytest.raises(TemplateNotFound) as ei:
        match_template(img, template, MatchConfig(min_score=0.6))
    assert ei.value.best_score < 0.6
    assert "best score" in str(ei.value)
    res = match_all(img, [template])
    assert isinstance(res["keyed"], TemplateNotFound)


def test_plain_cross_correlation_is_fooled_by_a_bright_region(template):
    """The seed's reason for NCC: plain CC prefers a bright blob to the right object."""
    img = draw((100.0, 120.0), 30.0)
    img[60:200, 200:300] = 255
    m_ncc = match_template(img, template, MatchConfig(method="ncc"))
    m_cc = match_template(img, template, MatchConfig(method="cc"))
    assert np.linalg.norm(m_ncc.centre_px - [100, 120]) < 0.5
    assert np.linalg.norm(m_cc.centre_px - [100, 120]) > 5.0


@pytest.fixture(scope="module")
def round_template():
    rng = np.random.default_rng(2)
    imgs = [draw(None, 0.0, gain=g, rng=rng, extra=[((160.0, 120.0), 0.0, False)]) for g in (0.8, 1.0, 1.2)]
    return learn_template("round", imgs, [(160.0, 120.0)] * 3, half_px=26, period_deg=0.0)


def test_look_alikes_are_assigned_not_swapped(template, round_template):
    """A round part and a keyed one side by side: each template takes its own part, whichever
    is first, at both orders of placement."""
    for keyed_at, round_at in (((90.0, 110.0), (225.0, 130.0)), ((225.0, 130.0), (90.0, 110.0))):
        img = draw(keyed_at, 200.0, extra=[(round_at, 0.0, False)], rng=np.random.default_rng(3))
        res = match_all(img, [round_template, template])
        assert isinstance(res["keyed"], Match) and isinstance(res["round"], Match), res
        assert np.linalg.norm(res["keyed"].centre_px - keyed_at) < 0.5
        assert np.linalg.norm(res["round"].centre_px - round_at) < 0.5
        assert abs((res["keyed"].angle_deg - 200.0 + 180) % 360 - 180) < 1.0


def test_two_equal_parts_for_one_template_are_ambiguous(template):
    """Two keyed parts and one keyed template: no silent pick of either."""
    img = draw((90.0, 110.0), 40.0, extra=[((225.0, 130.0), 300.0)], rng=np.random.default_rng(4))
    res = match_all(img, [template])
    assert isinstance(res["keyed"], TemplateAmbiguous), res
    assert "ambiguous" in str(res["keyed"]) and res["keyed"].other_score > 0.9


def test_stacked_scores_equal_opencv_ncc(template):
    """One matrix product over a stack of rotated templates gives OpenCV's TM_CCOEFF_NORMED."""
    from peghole.perception.template import _batch_scores, _unit_rows

    img = draw((150.3, 110.6), 33.0, rng=np.random.default_rng(5)).astype(np.float32)
    ts = [template.rotated(a) for a in (30.0, 33.0, 36.5)]
    n = ts[0].shape[0]
    win = img[110 - n // 2 - 3:110 + n // 2 + 4, 150 - n // 2 - 3:150 + n // 2 + 4]
    got = _batch_scores(win, _unit_rows(ts, "ncc"), n, "ncc")
    ref = np.stack([cv2.matchTemplate(win, t, cv2.TM_CCOEFF_NORMED) for t in ts])
    assert got.shape == ref.shape == (3, 7, 7)
    np.testing.assert_allclose(got, ref, atol=1e-4)
    assert np.argmax(got.max(axis=(1, 2))) == 1  # the true angle scores best


def test_recentre_puts_the_template_on_the_centre_of_rotation():
    """A template learned with its centre 0.3 px off the part's (the centre came through a
    slightly wrong camera model) errs by 0.3 px in a direction that turns with it; one view
    turned by half a period tells the offset, and the recentred template is right at every turn."""
    from peghole.perception.template import recentre

    rng = np.random.default_rng(11)
    c = np.array([160.0, 120.0])
    imgs = [draw(c, 0.0, gain=g, rng=rng) for g in (0.9, 1.1)]
    off = learn_template("keyed", imgs, [c + [0.0, 0.3]] * 2, half_px=26, period_deg=360.0)
    m180 = match_template(draw(c, 180.0, rng=rng), off)
    fixed = recentre(off, m180.centre_px - (c + [0.0, 0.3]), m180.angle_deg)
    for a in (90.0, 180.0, 250.0):
        img = draw(c, a, rng=np.random.default_rng(int(a)))
        e_off = np.linalg.norm(match_template(img, off).centre_px - c)
        e_fix = np.linalg.norm(match_template(img, fixed).centre_px - c)
        assert e_off > 0.2 and e_fix < 0.1, (a, e_off, e_fix)


def test_refine_ecc_recovers_a_known_turn_and_shift():
    """A view drawn at the believed pose against the part drawn up to 0.4 px and 0.6° away,
    brighter, noisy: the ECC alignment returns the true centre and the turn. (The drawing's own
    1/8 px rasterisation moves the key's short edges by up to 1/16 px: ~0.08° at its radius.)"""
    from peghole.perception.template import refine_ecc

    c0, a0 = np.array([160.0, 120.0]), 30.0
    view = draw(c0, a0, noise=0.0).astype(np.float32)[120 - 26:120 + 27, 160 - 26:160 + 27]
    for k, (d, turn) in enumerate((((0.31, -0.25), 0.45), ((-0.2, 0.35), -0.6), ((0.0, 0.0), 0.2))):
        c = c0 + d
        img = draw(c, a0 + turn, gain=1.2, offset=-20.0, rng=np.random.default_rng(k)).astype(np.float32)
        rho, centre, got = refine_ecc(img, view, c0)
        assert rho > 0.98
        assert np.linalg.norm(centre - c) < 0.05, (centre, c)
        assert abs(got - turn) < 0.1, (got, turn)


def test_refine_ecc_gives_up_on_a_view_that_does_not_fit():
    from peghole.perception.template import refine_ecc

    view = draw((160.0, 120.0), 0.0, noise=0.0).astype(np.float32)[94:147, 134:187]
    elsewhere = draw((60.0, 60.0), 0.0).astype(np.float32)  # the part is 100 px away
    assert refine_ecc(elsewhere, view, (160.0, 120.0)) is None
    with pytest.raises(Exception, match="odd side"):
        refine_ecc(elsewhere, view[:-1, :-1], (160.0, 120.0))
