"""Hole detection from the mesh alone, checked against the built-in parts' annotations."""

import numpy as np
import pytest
import trimesh

from peghole import spatial
from peghole.cad import builtin
from peghole.cad.detect import detect_holes, fit_circle, max_angular_gap
from peghole.errors import WorkpieceError

CENTER_TOL_M = 0.5e-3
AXIS_TOL_RAD = np.radians(0.5)
DIAMETER_TOL_M = 0.2e-3


def _match(detected, annotated):
    """Pair each annotated hole with the detected hole nearest to its centre."""
    return [(a, min(detected, key=lambda h: np.linalg.norm(h.center - a.center))) for a in annotated]


@pytest.mark.parametrize("part", ["panel", "plate"])
def test_detection_matches_annotations(part):
    wp = builtin.BUILTIN[part]()
    found = detect_holes(wp.mesh, wp.approach)
    assert len(found) == len(wp.holes) == 3
    assert [h.name for h in found] == ["hole1", "hole2", "hole3"]
    for ann, det in _match(found, wp.holes):
        assert np.linalg.norm(det.center - ann.center) < CENTER_TOL_M, (ann.name, det.center, ann.center)
        assert spatial.angle_between(det.axis, ann.axis) < AXIS_TOL_RAD, ann.name
        assert abs(det.diameter - ann.diameter) < DIAMETER_TOL_M, ann.name
        assert abs(det.depth - ann.depth) < 0.5e-3, ann.name
    # each annotated hole is matched by a different detection
    assert len({id(d) for _, d in _match(found, wp.holes)}) == 3


def test_names_sorted_by_x_then_y():
    found = detect_holes(builtin.plate().mesh)
    xs = [h.center[0] for h in found]
    assert xs == sorted(xs)
    assert np.allclose([h.center[0] for h in found], [-0.050, 0.010, 0.055], atol=1e-6)


def test_through_hole_entry_follows_approach():
    """With the part worked from below, a through hole's entry is the bottom face and the axis -z."""
    found = detect_holes(builtin.plate().mesh, approach=(0, 0, -1))
    assert len(found) == 3
    for h in found:
        assert h.axis[2] == pytest.approx(-1.0, abs=1e-9)
        assert h.center[2] == pytest.approx(-builtin.PLATE_SIZE[2], abs=1e-6)


def test_blind_hole_entry_is_its_open_end_and_boss_is_not_a_hole():
    """A 6 mm deep blind hole entered from +z; even with approach -z its entry stays on top.
    A cylindrical pin standing on the block (normals pointing away from its axis) is not a hole."""
    block = trimesh.creation.box((0.06, 0.06, 0.02), spatial.transform_from(p=[0, 0, -0.01]))
    pin = trimesh.creation.cylinder(radius=0.004, height=0.010, sections=48,
                                    transform=spatial.transform_from(p=[0.018, 0.018, 0.004]))
    drill = trimesh.creation.cylinder(radius=0.005, height=0.008, sections=48,
                                      transform=spatial.transform_from(p=[-0.01, 0, -0.002]))
    solid = trimesh.boolean.difference([trimesh.boolean.union([block, pin], engine="manifold"), drill],
                                       engine="manifold")
    for approach in [(0, 0, 1), (0, 0, -1)]:
        found = detect_holes(solid, approach)
        assert len(found) == 1, approach
        h = found[0]
        assert np.allclose(h.center, [-0.01, 0, 0], atol=1e-6)
        assert np.allclose(h.axis, [0, 0, 1], atol=1e-9)
        assert h.depth == pytest.approx(0.006, abs=1e-6)
        assert h.diameter == pytest.approx(0.010, abs=1e-5)


def test_detection_follows_a_rigid_motion():
    wp = builtin.plate()
    T_new_part = spatial.transform_from_rotvec([0.3, -0.5, 0.9], [0.1, -0.2, 0.05])
    moved = wp.mesh.copy().apply_transform(T_new_part)
    approach_new = spatial.rotate(T_new_part, wp.approach)
    found = detect_holes(moved, approach_new)
    assert len(found) == 3
    for ann, det in _match(found, [h.transformed(T_new_part) for h in wp.holes]):
        assert np.linalg.norm(det.center - ann.center) < 1e-5
        assert spatial.angle_between(det.axis, ann.axis) < 1e-6


def test_diameter_limits_and_no_holes():
    wp = builtin.plate()  # holes of 8, 10, 12 mm
    assert [h.diameter for h in detect_holes(wp.mesh, min_diameter=0.009, max_diameter=0.011)] == \
        [pytest.approx(0.010, abs=1e-5)]
    assert detect_holes(trimesh.creation.box((0.1, 0.1, 0.01))) == []
    # a solid cylinder's outer wall points away from the axis: a pin, not a hole
    assert detect_holes(trimesh.creation.cylinder(radius=0.01, height=0.02, sections=64)) == []


def test_bad_inputs_rejected():
    with pytest.raises(WorkpieceError, match="non-empty"):
        detect_holes(trimesh.Trimesh())
    with pytest.raises(WorkpieceError, match="approach"):
        detect_holes(builtin.plate().mesh, approach=(0, 0, 0))


def test_fit_circle_and_gap_helpers():
    a = np.linspace(0, 2 * np.pi, 7, endpoint=False)
    c, r, rms = fit_circle(np.column_stack([3 + 2 * np.cos(a), -1 + 2 * np.sin(a)]))
    assert np.allclose(c, [3, -1]) and r == pytest.approx(2.0) and rms < 1e-12
    assert max_angular_gap(np.radians([0, 90, 180])) == pytest.approx(np.pi)
