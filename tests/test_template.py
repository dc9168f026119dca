"""Template matching: a rotated, brightened object at a known sub-pixel position; a missing object."""

import time

import cv2
import numpy as np
import pytest

from peghole.perception.template import MatchConfig, TemplateNotFound, learn_template, match_all, match_template

SS = 8  # super-sampling of the synthetic drawing


def keyed_outline(r_px: float, angle_deg: float) -> np.ndarray:
    """(N, 2) outline of a round part with a key along its +x, turned CCW on screen (v down)."""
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
    for c, a in [(centre, angle_deg)] + ([extra] if extra else []):
        if c is None:
            continue
        pts = (keyed_outline(r_px, a) + np.asarray(c)) * SS + (SS - 1) / 2.0  # pixel centres at integers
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
    assert max(aerrs) < 0.5, aerrs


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
