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
from peghole.perception.scan_guard import ScanBudget, ScanCheckError, cap_points, sanitize_points
from peghole.sensors.camera import Intrinsics, points_from_depth

UNIT_SCALE = {"mm": 1e-3, "m": 1.0}
CLOUD_SUFFIXES = (".ply", ".pcd", ".xyz", ".pts")
DEPTH_SUFFIXES = (".png", ".tif", ".tiff")
MESH_SUFFIXES = (".ply", ".stl", ".obj", ".off", ".glb", ".gltf")
PART_EXTENT_M = (0.005, 5.0)  # plausible largest side of a part
MAX_LOAD_POINTS = 5_000_000  # a scan file is voxel-downsampled to this on load (120 MB as float64)
MAX_FILE_POINTS = 100_000_000  # a file that says it holds more is refused before it is read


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


def _ply_header(path: Path) -> tuple[str, int, list[str], int]:
    """(format, vertex count, vertex property names, header bytes) of a PLY file."""
    with open(path, "rb") as f:
        head = f.read(65536)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise SensorError(f"{path}: not a PLY file (no 'ply' ... 'end_header' header)")
    fmt, count, props, in_vertex = "", 0, [], False
    for line in head[:end].decode("ascii", "replace").splitlines():
        w = line.split()
        if not w:
            continue
        if w[0] == "format":
            fmt = w[1]
        elif w[0] == "element":
            in_vertex = w[1] == "vertex"
            if in_vertex:
                count = int(w[2])
        elif w[0] == "property" and in_vertex:
            props.append(w[-1])
    nl = head.find(b"\n", end)
    return fmt, count, props, nl + 1


def _read_ascii_ply(path: Path, count: int, props: list[str], header_bytes: int) -> np.ndarray:
    """x, y, z of an ASCII PLY's vertices with numpy, which reads nan/inf tokens (Open3D's reader
    stops at them and returns uninitialised memory for the rest)."""
    try:
        cols = [props.index(c) for c in ("x", "y", "z")]
    except ValueError:
        raise SensorError(f"{path}: the PLY vertices have no x, y, z properties ({props})") from None
    with open(path, "rb") as f:
        f.seek(header_bytes)
        try:
            a = np.loadtxt(f, dtype=np.float64, usecols=cols, max_rows=count, ndmin=2)
        except ValueError as e:
            raise SensorError(f"{path}: an ASCII PLY vertex line is not numbers ({e})") from None
    if len(a) != count:
        raise SensorError(f"{path}: the header says {count} vertices, the file holds {len(a)}")
    return a


def _file_point_count(path: Path, suffix: str) -> int | None:
    """How many points the file says it holds (PLY/PCD headers, NPY shapes); None if unknown."""
    if suffix == ".ply":
        return _ply_header(path)[1]
    if suffix == ".pcd":
        with open(path, "rb") as f:
            for line in f.read(4096).decode("ascii", "replace").splitlines():
                if line.startswith("POINTS"):
                    return int(line.split()[1])
    return None


def read_scan(path: str | Path, units: str = "m", intrinsics: Intrinsics | str | Path | None = None,
              T_base_cam: np.ndarray | None = None, budget: ScanBudget | None = None,
              max_points: int = MAX_LOAD_POINTS) -> Scan:
    """One scan file -> Scan (metres). Point clouds: PLY/PCD/XYZ, or NPY of shape (N, 3).
    Depth images: PNG/TIFF, or NPY of shape (H, W), with ``intrinsics``. Memory stays bounded:
    NaN rows and absurd coordinates are dropped (scan_guard.sanitize_points, a warning when many),
    more than ``max_points`` are voxel-downsampled (a warning), and a file that says it holds more
    than MAX_FILE_POINTS is refused before it is read."""
    path = Path(path)
    if not path.is_file():
        raise SensorError(f"scan file {path} not found")
    s = _scale(units)
    budget = budget or ScanBudget()
    suffix = path.suffix.lower()
    K = read_intrinsics(intrinsics) if isinstance(intrinsics, (str, Path)) else intrinsics
    n_file = _file_point_count(path, suffix)
    if n_file is not None and n_file > MAX_FILE_POINTS:
        raise ScanCheckError(f"{path}: the file says it holds {n_file} points, more than {MAX_FILE_POINTS} that fit "
                             "the memory budget; downsample it first (e.g. a voxel grid)")
    if suffix == ".npy":
        a = np.load(path, allow_pickle=False, mmap_mode="r")
        if a.ndim == 2 and a.shape[0] * a.shape[1] > 3 * MAX_FILE_POINTS:
            raise ScanCheckError(f"{path}: {a.shape} is more than the memory budget of {MAX_FILE_POINTS} points")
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

        header = _ply_header(path) if suffix == ".ply" else None
        if header is not None and header[0] == "ascii":
            pts = _read_ascii_ply(path, *header[1:]) * s
        else:
            pcd = o3d.io.read_point_cloud(str(path), remove_nan_points=False, remove_infinite_points=False)
            pts = np.asarray(pcd.points, dtype=np.float64) * s
        if len(pts) == 0:
            raise SensorError(f"{path}: no points read (empty, a mesh without vertices, or an unsupported PLY layout)")
    else:
        raise SensorError(f"{path}: unknown scan format {suffix!r}; use PLY, PCD, XYZ, NPY, or a depth PNG with "
                          "--intrinsics")
    pts = cap_points(sanitize_points(pts, str(path), budget), str(path), max_points)
    origin = T = None
    if T_base_cam is not None:  # a cloud in the camera frame with its pose
        T = spatial.check_transform(np.asarray(T_base_cam, float), f"{path} T_base_cam")
        pts, origin = spatial.apply(T, pts), T[:3, 3].copy()
    return Scan(pts, str(path), origin, None, None, T)


class ViewSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    cloud: str
    T_base_cam: list[list[float]]


class ViewsSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    units: Literal["mm", "m"] | None = None
    intrinsics: str | None = None
    views: list[ViewSpec]


def read_views(folder: str | Path, units: str | None = None,
               budget: ScanBudget | None = None) -> tuple[list[Scan], str]:
    """The views of a ``--views`` folder (module docstring): each Scan in the *camera* frame with
    its T_base_cam; returns (scans, units used). ``units`` overrides the file's. Each view is
    sanitized and capped at ``budget.max_points`` (scan_guard); the poses are orthonormalized
    within spatial.ORTHONORMAL_TOL (a warning)."""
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
        T = spatial.check_transform(T, f"{f}: view {i} T_base_cam")  # orthonormalized within 1e-3
        s = read_scan(folder / v.cloud, u, K, budget=budget,
                      max_points=(budget or ScanBudget()).max_points)  # camera frame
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
