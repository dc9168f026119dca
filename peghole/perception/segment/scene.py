"""Random table scenes of seed 002's cell: workpiece B among distractors under the fixed
structured-light camera; a pure function of its config and a generator.

B lies on its housing (bore up) at a random position and yaw; 3-6 distractors (boxes,
cylinders, tubes with a bore, a lying male plug A, a housing-like decoy without a bore) lie
around it, some within a few millimetres of it (what Euclidean clustering cannot split).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh
from pydantic import BaseModel, ConfigDict, Field

from peghole import spatial
from peghole.sensors.plug_sensor import PlugSensorConfig
from peghole.sensors.structured_light import StructuredLightConfig

TARGET = "plug_b"


class PlugSceneConfig(BaseModel):
    """Where the camera is and what lies on the table (metres, degrees)."""

    model_config = ConfigDict(extra="forbid")

    camera: StructuredLightConfig = Field(default_factory=StructuredLightConfig)
    camera_eye_m: tuple[float, float, float] = (0.50, -0.10, 0.45)
    camera_target_m: tuple[float, float, float] = (0.50, 0.0, 0.0)
    part_center_m: tuple[float, float] = (0.50, 0.0)
    part_range_m: tuple[float, float] = Field((0.05, 0.04), description="B's xy offset: uniform in +-range")
    distractors: tuple[int, int] = Field((3, 6), description="count: uniform in [lo, hi]")
    distractor_range_m: tuple[float, float] = (0.09, 0.07)
    gap_m: tuple[float, float] = Field((0.002, 0.02), description="footprint gap to its neighbours, uniform")
    table_size_m: tuple[float, float] = (0.8, 0.6)
    sensor: PlugSensorConfig = Field(default_factory=PlugSensorConfig, description="the depth noise profile: "
                                     "structured light (the cell's own), a D435 (nominal or hard world) or a ToF "
                                     "(sensors/plug_sensor.py, issue #22)")

    def T_base_cam(self) -> np.ndarray:
        """The camera's true pose in the base (= world) frame."""
        return spatial.look_at(self.camera_eye_m, self.camera_target_m, up=[0.0, 1.0, 0.0])


@dataclass
class PlugScene:
    T_base_part: np.ndarray  # B's true pose
    objects: list[tuple[str, trimesh.Trimesh, np.ndarray]] = field(default_factory=list)  # (name, mesh, T_base_mesh)


def _resting(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, float]:
    """The mesh shifted to rest on z = 0, centred in xy; with its footprint radius."""
    m = mesh.copy()
    lo, hi = m.bounds
    m.apply_translation([-0.5 * (lo[0] + hi[0]), -0.5 * (lo[1] + hi[1]), -lo[2]])
    return m, float(np.max(np.linalg.norm(m.vertices[:, :2], axis=1)))


def _distractor(rng: np.random.Generator) -> tuple[str, trimesh.Trimesh]:
    kind = rng.choice(["box", "cylinder", "tube", "plug_a", "decoy"], p=[0.25, 0.2, 0.2, 0.15, 0.2])
    u = rng.uniform
    if kind == "box":
        m = trimesh.creation.box((u(0.012, 0.045), u(0.012, 0.045), u(0.006, 0.03)))
    elif kind == "cylinder":
        m = trimesh.creation.cylinder(radius=u(0.006, 0.018), height=u(0.008, 0.035), sections=48)
    elif kind == "tube":
        r = u(0.009, 0.016)
        m = trimesh.creation.annulus(r_min=r * u(0.5, 0.8), r_max=r, height=u(0.01, 0.03), sections=48)
    elif kind == "plug_a":
        from peghole.cad.plugs import plug_a

        m = plug_a().mesh
        m = m.copy().apply_transform(spatial.transform_from(spatial.rotvec_to_matrix([np.pi / 2, 0.0, 0.0])))
    else:  # a housing with a collar but no bore, of another size
        sx, sy, sz = u(0.025, 0.04), u(0.022, 0.034), u(0.01, 0.018)
        box = trimesh.creation.box((sx, sy, sz), spatial.transform_from(p=[0, 0, 0.5 * sz]))
        rc = u(0.008, 0.5 * min(sx, sy))
        col = trimesh.creation.cylinder(radius=rc, height=u(0.005, 0.012), sections=48)
        col.apply_translation([0, 0, sz + 0.5 * col.extents[2] - 0.001])
        m = trimesh.util.concatenate([box, col])
    return str(kind), m


def sample_scene(cfg: PlugSceneConfig, rng: np.random.Generator) -> PlugScene:
    """B at a random pose on the table and distractors that do not overlap it or each other."""
    from peghole.cad.plugs import plug_b

    b = plug_b().mesh
    yaw = rng.uniform(-np.pi, np.pi)
    xy = np.asarray(cfg.part_center_m) + rng.uniform(-1, 1, 2) * np.asarray(cfg.part_range_m)
    T_b = spatial.transform_from(spatial.rotvec_to_matrix([0.0, 0.0, yaw]), [xy[0], xy[1], 0.0])
    r_b = float(np.max(np.linalg.norm(b.vertices[:, :2], axis=1)))
    placed = [(xy, r_b)]
    scene = PlugScene(T_b, [(TARGET, b, T_b)])
    n = int(rng.integers(cfg.distractors[0], cfg.distractors[1] + 1))
    for i in range(n):
        kind, m = _distractor(rng)
        m, r = _resting(m)
        for _ in range(60):
            c = np.asarray(cfg.part_center_m) + rng.uniform(-1, 1, 2) * np.asarray(cfg.distractor_range_m)
            gap = rng.uniform(*cfg.gap_m)
            if all(np.linalg.norm(c - p) >= r + rp + gap for p, rp in placed):
                break
        else:
            continue
        T = spatial.transform_from(spatial.rotvec_to_matrix([0.0, 0.0, rng.uniform(-np.pi, np.pi)]), [c[0], c[1], 0.0])
        placed.append((c, r))
        scene.objects.append((f"{kind}_{i}", m, T))
    return scene


def raycast_scene(cfg: PlugSceneConfig, scene: PlugScene):
    """The scene (table top at z = 0 and the objects) in an Open3D ray caster; returns it and the
    geometry id of B."""
    from peghole.sensors.render import RaycastScene

    rc = RaycastScene()
    sx, sy = cfg.table_size_m
    table = trimesh.creation.box((sx, sy, 0.02))
    rc.add(table.vertices, table.faces, spatial.transform_from(p=[cfg.part_center_m[0], cfg.part_center_m[1], -0.01]),
           "table")
    gid_b = -1
    for name, m, T in scene.objects:
        g = rc.add(np.asarray(m.vertices), np.asarray(m.faces), T, name)
        if name == TARGET:
            gid_b = g
    return rc, gid_b


def render_scene(cfg: PlugSceneConfig, scene: PlugScene, rng: np.random.Generator,
                 downsample: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(noisy depth (H, W) m, label (H, W) uint8: 1 where the ray hit B) from the true camera."""
    from peghole.sensors.structured_light import render_depth

    rc, gid_b = raycast_scene(cfg, scene)
    if cfg.sensor.noise == "structured_light":
        depth, gid = render_depth(rc, cfg.T_base_cam(), cfg.camera, rng, downsample)
    else:  # a D435's or a ToF's noise on the same pixels (sensors/plug_sensor.py)
        from peghole.sensors.plug_sensor import noisy_depth

        K = cfg.camera.intrinsics(downsample)
        ideal, cos, gid = rc.render(cfg.T_base_cam(), K)
        z = np.where(np.isfinite(ideal), ideal, 0.0)
        depth = noisy_depth(z, cos, K.fx, cfg.sensor, rng)
        gid = np.where(np.isfinite(ideal), gid, -1)
    return depth.astype(np.float32), (gid == gid_b).astype(np.uint8)
