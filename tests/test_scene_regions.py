"""Finding a part in a whole recorded scan without a ROI (perception/scene_regions.py, issue #16):
two copies of the part on a table are reported as found twice, with where, never one picked."""

import numpy as np
import pytest

from peghole import spatial


@pytest.mark.slow
def test_two_copies_are_found_twice_with_where():
    import trimesh

    from peghole.cad import load_workpiece
    from peghole.perception.scene_match import SceneMatchConfig
    from peghole.perception.scene_regions import find_model_anywhere
    from peghole.sensors.camera import Intrinsics, points_from_depth
    from peghole.sensors.render import RaycastScene

    plate = load_workpiece("plate")
    V, F = np.asarray(plate.mesh.vertices), np.asarray(plate.mesh.faces)
    table = trimesh.creation.box((0.8, 0.6, 0.02), spatial.transform_from(p=[0, 0, -0.01]))
    T_copies = [spatial.transform_from(spatial.rotvec_to_matrix([0, 0, np.radians(a)]), [x, y, -V[:, 2].min()])
                for a, x, y in [(25, -0.12, 0.03), (-70, 0.13, -0.04)]]
    scene = RaycastScene()
    scene.add(table.vertices, table.faces, np.eye(4), "table")
    for k, T in enumerate(T_copies):
        scene.add(V, F, T, f"copy{k}")
    K = Intrinsics.from_fov(320, 240, 60.0)
    T_world_cam = spatial.look_at([0.0, -0.15, 0.55], [0, 0, 0], up=(0, 1, 0))
    depth, _, _ = scene.render(T_world_cam, K)
    P = spatial.apply(T_world_cam, points_from_depth(depth, K)[0])
    # the plate is 12 mm thick: the default 12 mm plane band would hide it (as on the SICK scan)
    r = find_model_anywhere(P, V, F, SceneMatchConfig(plane_threshold_m=0.004), 0, T_world_cam[:3, 3])
    assert not r.found and r.verdict.startswith("found twice"), r.verdict
    assert r.scene["candidates_found"] == 2
    centre = 0.5 * (V.min(0) + V.max(0))
    for T in T_copies:  # both places named, in mm, to the millimetre
        c = spatial.apply(T, centre[None])[0] * 1e3
        assert f"({c[0]:.0f}, {c[1]:.0f}, {c[2]:.0f}) mm" in r.verdict, (c, r.verdict)
