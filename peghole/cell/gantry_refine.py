"""Render-and-compare refinement of the gantry cell's matches (after the NCC search).

The fused templates are learned on the optical axis, so they show no side wall of a peg and the
inner walls of a hole only as seen head-on; an object 100 mm off the axis shows ~10 px of wall
on one side, and the NCC peak of a one-fold (keyed) or six-fold part turns with it (p95
0.4° where the target is 0.3°). The cell knows its parts (the same geometry the gantry picks),
its calibrated top camera and its light, so each match is checked against a view of the object
drawn where the match puts it:

1. the match (image centre, angle) becomes a table pose (x, y, yaw) through the calibrated top
   camera at the height of the object's face (``cell.gantry_vision.table_pose``);
2. the object alone on the table (its model built once, in its own frame) is ray cast from the
   calibrated camera's pose relative to that table pose, as an ideal pinhole
   (``sensors.shaded.render_window``: the same shading, super-sampling and blur as the cell's
   camera model, no gain, illumination field or noise), a window of the template's size
   centred on the pose's projection;
3. ``perception.template.refine_ecc`` aligns that window with the undistorted image (rotation
   and translation, enhanced correlation coefficient): the turn and shift it needs are the
   match's residual error.

Nothing here reads the true scene: the pose, the camera and the parts are the cell's beliefs.
A refinement that fails (no convergence, more than ``max_shift_px`` / ``max_turn_deg``) keeps the
NCC match.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from peghole import spatial
from peghole.perception.template import Match, refine_ecc
from peghole.sensors.shaded import Camera, RayScene, ShadingConfig, ray_scene, render_window
from peghole.sim.gantry import GantryScene, GantrySceneConfig, GantrySim, ObjectPose, box_mesh


@lru_cache(maxsize=64)
def _object_scene(scene_json: str, name: str) -> RayScene:
    """Object ``name`` (e.g. ``peg_keyed``) in its own frame (centre at the origin, yaw 0), built
    by the same MuJoCo builder as the cell's scene, on a 0.2 m square of the table's top: ray
    cast from the camera's pose relative to the object, it is built once per object."""
    sc = GantrySceneConfig.model_validate_json(scene_json)
    kind, shape = name.split("_", 1)
    o = ObjectPose(name, shape, kind, np.zeros(2), 0.0)
    sim = GantrySim(GantryScene(sc, [o] if kind == "peg" else [], [o] if kind == "hole" else []), settle_s=0.0)
    meshes = sim.geoms_for_render()
    table = next(m for m in meshes if m[3] == "table")
    V, F = box_mesh(np.array([0.1, 0.1, 0.01]))
    parts = [m for m in meshes if m[3].startswith(name + "_")]
    return ray_scene(parts + [(V - [0.0, 0.0, 0.01], F, table[2], "table")])


def prepare_views(scene: GantrySceneConfig, names) -> None:
    """Build the models of the objects ``names`` (learning time, not matching time)."""
    for n in names:
        _object_scene(scene.model_dump_json(), n)


def refine_by_render(image_f32: np.ndarray, m: Match, name: str, xy: np.ndarray, yaw: float, z: float,
                     cam: Camera, scene: GantrySceneConfig, shading: ShadingConfig, half: int,
                     period_deg: float, max_shift_px: float = 2.0, max_turn_deg: float = 2.0) -> Match | None:
    """The match ``m`` of object ``name`` corrected against a view rendered at its table pose
    (``xy``, ``yaw``; face at height ``z``) by the calibrated camera ``cam`` (its pinhole part:
    ``image_f32`` is the undistorted image). None where the alignment fails."""
    centre = cam.project_ideal(np.array([[xy[0], xy[1], z]]))[0]
    T_wo = spatial.transform_from_rotvec([0.0, 0.0, yaw], [xy[0], xy[1], 0.0])  # the object on the table
    light = T_wo[:3, :3].T @ np.asarray(shading.light_dir, np.float64)  # the light in the object's frame
    flat = shading.model_copy(update={"gain_range": (1.0, 1.0), "offset_range_gray": (0.0, 0.0), "light_gradient": 0.0,
                                      "vignetting": 0.0, "noise_sigma_gray": 0.0, "light_dir": tuple(light)})
    view = render_window(_object_scene(scene.model_dump_json(), name), cam.K, spatial.invert(T_wo) @ cam.T_world_cam,
                         flat, centre, half)
    r = refine_ecc(image_f32, view, m.centre_px, max_shift_px, max_turn_deg, rotate=period_deg > 0)
    if r is None:
        return None
    rho, c, turn = r
    angle = m.angle_deg + turn
    return Match(m.name, c, float(angle % period_deg) if period_deg > 0 else float(angle), rho)
