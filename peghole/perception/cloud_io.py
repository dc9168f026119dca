"""Read a user's recorded scan: point clouds (PLY, PCD, NPY), depth images (PNG/NPY + intrinsics),
several views with their camera poses (a folder with ``poses.yaml``), and bare meshes.

Everything comes back in metres; ``units`` says what the file holds (``mm`` or ``m``; a 16-bit
depth PNG holds one count per unit). A depth image is back-projected in its camera frame (or
the base frame when a pose is given), and the camera centre is kept as the sensor position.

``poses.yaml`` (one per ``--views`` folder; camera poses always in metres)::

    units: mm                # what the clouds / depth images hold
    intrinsics: camera.yaml  # only for depth-image views (see read_intrinsics)
    views:
      - cloud: view_00.ply   # points in the camera frame (PLY, PCD, NPY or a depth image)
        T_base_cam: [[1, 0, 0, 0.1], [0, 1, 0, 0], [0, 0, 1, 0.5], [0, 0, 0, 1]]
      - cloud: view_01.png
        T_base_cam: [...]
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, ValidationError

from peghole import spatial
from peghole.errors import SensorError, WorkpieceError
from peghole.sensors.camera import Intrinsics, points_from_depth

UNIT_SCALE = {"mm": 1e-3, "m": 1.0}
CLOUD_SUFFIXES = (".ply", ".pcd", ".xyz", ".pts")
DEPTH_SUFFIXES = (".png", ".tif", ".tiff")
MESH_SUFFIXES = (".ply", ".stl", ".obj", ".off", ".glb", ".gltf")
PART_EXTENT_M = (0.005, 5.0)  # plausible largest side of a part


@dataclass
class Scan:
    """A recorded scan in metres. ``origin``: the sensor position in the points' frame when the
    file tells it (depth images, views with poses); ``depth``/``K``/``T_base_cam``: the depth
    image behind it, when there is one (the direct hole measurement needs it)."""

    points: np.ndarray
    source: str
    origin: np.ndarray | None = None
    depth: np.ndarray | None = None
    K: Intrinsics | None = None
    T_base_cam: np.ndarray | None = None


def _scale(units: str) -> float:
    if units not in UNIT_SCALE:
        raise SensorError(f"units must be 'mm' or 'm', got {units!r}")
    return UNIT_SCALE[units]


def read_intrinsics(path: str | Path) -> Intrinsics:
    """Pinhole intrinsics from a peghole calibration file (``peghole calibrate``) or a plain
    YAML/JSON mapping with fx, fy, cx, cy, width, height (pixels)."""
    from peghole.config import read_yaml

    path = Path(path)
    doc = read_yaml(path, SensorError, "intrinsics file")
    if isinstance(doc, dict) and "peghole_calibration" in doc:
        from peghole.calibration.io import load_calibration

        cal = load_calibration(path)
        if cal.intrinsics is None:
            raise SensorError(f"{path}: the calibration file holds no intrinsics")
        return cal.intrinsics
    try:
        return Intrinsics(int(doc["width"]), int(doc["height"]), float(doc["fx"]), float(doc["fy"]),
                          float(doc["cx"]), float(doc["cy"]))
    except (KeyError, TypeError, ValueError) as e:
        raise SensorError(f"{path}: intrinsics need width, height, fx, fy, cx, cy in pixels ({e!r} missing or "
                          "invalid), or a peghole calibration file") from None


def _read_depth_image(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise SensorError(f"{path}: not readable as an image")
    if img.ndim != 2:
        raise SensorError(f"{path}: a depth image has one channel (16-bit or float), this one has {img.shape[2]}")
    return img.astype(np.float64)


def depth_scan(depth_units: np.ndarray, K: Intrinsics, units: str, source: str,
               T_base_cam: np.ndarray | None = None) -> Scan:
    """Back-project a depth image (z-depth in ``units``, 0/NaN = no return) into a Scan."""
    depth = np.where(np.isfinite(depth_units), depth_units, 0.0) * _scale(units)
    if depth.shape != (K.height, K.width):
        raise SensorError(f"{source}: depth image is {depth.shape[1]}x{depth.shape[0]} px but the intrinsics are "
                          f"{K.width}x{K.height}")
    pts, _ = points_from_depth(depth, K)
    if len(pts) == 0:
        raise SensorError(f"{source}: the depth image has no valid pixel")
    T = np.eye(4) if T_base_cam is None else spatial.check_transform(np.asarray(T_base_cam, float), f"{source} T_base_cam")
    return Scan(spatial.apply(T, pts), source, T[:3, 3].copy(), depth, K, T)


def read_scan(path: str | Path, units: str = "m", intrinsics: Intrinsics | str | Path | None = None,
              T_base_cam: np.ndarray | None = None) -> Scan:
    """One scan file -> Scan (metres). Point clouds: PLY/PCD/XYZ, or NPY of shape (N, 3).
    Depth images: PNG/TIFF, or NPY of shape (H, W), with ``intrinsics``."""
    path = Path(path)
    if not path.is_file():
        raise SensorError(f"scan file {path} not found")
    s = _scale(units)
    suffix = path.suffix.lower()
    K = read_intrinsics(intrinsics) if isinstance(intrinsics, (str, Path)) else intrinsics
    if suffix == ".npy":
        a = np.load(path, allow_pickle=False)
        if a.ndim == 2 and a.shape[1] == 3 and K is None:
            pts = a.astype(np.float64) * s
        elif a.ndim == 2 and K is not None:
            return depth_scan(a.astype(np.float64), K, units, str(path), T_base_cam)
        else:
            raise SensorError(f"{path}: an NPY scan is a (N, 3) point array, or a (H, W) depth image with "
                              f"--intrinsics; got shape {a.shape}")
    elif suffix in DEPTH_SUFFIXES:
        if K is None:
            raise SensorError(f"{path}: a depth image needs --intrinsics (fx, fy, cx, cy, width, height)")
        return depth_scan(_read_depth_image(path), K, units, str(path), T_base_cam)
    elif suffix in CLOUD_SUFFIXES:
        import open3d as o3d

        pcd = o3d.io.read_point_cloud(str(path))
        pts = np.asarray(pcd.points, dtype=np.float64) * s
        if len(pts) == 0:
            raise SensorError(f"{path}: no points read (empty, a mesh without vertices, or an unsupported PLY layout)")
    else:
        raise SensorError(f"{path}: unknown scan format {suffix!r}; use PLY, PCD, XYZ, NPY, or a depth PNG with "
                          "--intrinsics")
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) == 0:
        raise SensorError(f"{path}: every point is NaN or infinite")
    origin = None
    if T_base_cam is not None:  # a cloud in the camera frame with its pose
        T = spatial.check_transform(np.asarray(T_base_cam, float), f"{path} T_base_cam")
        pts, origin = spatial.apply(T, pts), T[:3, 3].copy()
    return Scan(pts, str(path), origin, None, None, None if T_base_cam is None else np.asarray(T_base_cam, float))


class ViewSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    cloud: str
    T_base_cam: list[list[float]]


class ViewsSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    units: Literal["mm", "m"] | None = None
    intrinsics: str | None = None
    views: list[ViewSpec]


def read_views(folder: str | Path, units: str | None = None) -> tuple[list[Scan], str]:
    """The views of a ``--views`` folder (module docstring): each Scan in the *camera* frame with
    its T_base_cam; returns (scans, units used). ``units`` overrides the file's."""
    import yaml

    folder = Path(folder)
    f = folder / "poses.yaml"
    if not f.is_file():
        raise SensorError(f"{folder}: no poses.yaml; a --views folder holds poses.yaml (units, views: cloud + "
                          "T_base_cam per view) and the view files - see peghole/perception/cloud_io.py")
    try:
        spec = ViewsSpec.model_validate(yaml.safe_load(f.read_text()))
    except (yaml.YAMLError, ValidationError) as e:
        raise SensorError(f"{f}: {e}") from None
    u = units or spec.units
    if u is None:
        raise SensorError(f"{f}: say the units of the view files (`units: mm` or `units: m`, or --units)")
    K = read_intrinsics(folder / spec.intrinsics) if spec.intrinsics else None
    scans = []
    for i, v in enumerate(spec.views):
        T = np.asarray(v.T_base_cam, float)
        if T.shape != (4, 4):
            raise SensorError(f"{f}: view {i} T_base_cam must be 4x4, got {T.shape}")
        spatial.check_transform(T, f"{f}: view {i} T_base_cam")
        s = read_scan(folder / v.cloud, u, K)  # camera frame
        s.T_base_cam = T
        s.origin = T[:3, 3].copy()
        scans.append(s)
    if not scans:
        raise SensorError(f"{f}: no views listed")
    return scans, u


def write_views(folder: str | Path, clouds_cam: list[np.ndarray], T_base_cam: list[np.ndarray], units: str = "m") -> Path:
    """Write clouds (camera frame, metres) as PLY files plus poses.yaml that read_views reads back."""
    import open3d as o3d
    import yaml

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    k = 1.0 / _scale(units)
    views = []
    for i, (P, T) in enumerate(zip(clouds_cam, T_base_cam)):
        name = f"view_{i:02d}.ply"
        o3d.io.write_point_cloud(str(folder / name), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(P) * k)))
        views.append({"cloud": name, "T_base_cam": np.asarray(T, float).tolist()})
    path = folder / "poses.yaml"
    path.write_text(yaml.safe_dump({"units": units, "views": views}, sort_keys=False, default_flow_style=None))
    return path


def load_mesh_file(path: str | Path) -> tuple[np.ndarray, np.ndarray, str]:
    """A bare mesh (no holes YAML) -> (vertices in metres, faces, note on the units). The units
    follow from the size: a largest side over 5 "metres" is taken as millimetres."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise WorkpieceError(f"mesh file {path} not found")
    try:
        m = trimesh.load(str(path), force="mesh", process=False)
    except Exception as e:  # trimesh raises many kinds on a corrupt file
        raise WorkpieceError(f"{path}: could not be read as a mesh ({type(e).__name__}: {e})") from e
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        raise WorkpieceError(f"{path}: no triangles (a point cloud or an empty file?); give a triangle mesh")
    V = np.asarray(m.vertices, dtype=np.float64)
    ext = float(np.max(V.max(0) - V.min(0)))
    lo, hi = PART_EXTENT_M
    if ext > hi:
        V, note = V * 1e-3, f"largest side {ext:.4g} read as mm"
    elif ext >= lo:
        note = f"largest side {ext:.4g} read as m"
    else:
        raise WorkpieceError(f"{path}: the mesh's largest side is {ext:.3g} units: too small for a part in mm or m")
    return V, np.asarray(m.faces, dtype=np.int64), note
