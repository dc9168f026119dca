"""Calibration files (YAML) and real calibration data sets.

**Calibration file** (written by ``save_calibration``, read by ``load_calibration``)::

    peghole_calibration: 1
    mount: in-hand                 # or to-hand; absent for an intrinsics-only file
    method: daniilidis             # the AX = XB method the result comes from
    T_flange_cam:                  # in-hand; to-hand: T_base_cam
      translation_m: [x, y, z]
      quaternion_xyzw: [qx, qy, qz, qw]
    T_base_target: {...}           # the other constant (to-hand: T_flange_target)
    intrinsics:
      width_px: 640
      height_px: 480
      fx_px: ...; fy_px: ...; cx_px: ...; cy_px: ...
      dist_k1_k2_p1_p2_k3: [k1, k2, p1, p2, k3]
      distortion_model: k1k2k3
      rms_px: 0.03
      view_rms_px: {name: px}
      rejected_views: {name: reason}
    figures:                       # the numbers behind the result
      reprojection_error_mm: ...   # E of seed 002 eq. 3, after filtering
      reprojection_error_unfiltered_mm: ...
      removed_samples: [names]
      deviation_mm: {name: mm}     # each sample's ‖p_i − p̄‖
      methods: {tsai: {reprojection_error_mm, filtered_reprojection_error_mm, removed_samples}, ...}
      point_to_point_error_mm: {mean, max}   # when check views exist
      translation_error_mm / rotation_error_deg  # simulation only, against the true mount
    samples: [names]

**Real data** for ``peghole calibrate ... --images DIR --robot-poses FILE``:

* ``DIR`` holds the images (``.png``, ``.jpg``, ``.jpeg``, ``.bmp``, ``.tif``); each is named by its
  file name;
* ``FILE`` gives, per image, the flange pose in the robot base frame (``T_base_flange``: what the
  robot reports for its flange / tool0 when the image was taken), metres and a unit quaternion:

  - YAML: ``poses: [{image: img_00.png, translation_m: [x, y, z], quaternion_xyzw: [qx, qy, qz, qw]}, ...]``
  - CSV with the header ``image,x_m,y_m,z_m,qx,qy,qz,qw``
  - ROS-Industrial calibration (rct) ``cal_data.yaml``: ``data: [{pose: poses/0.yaml, image:
    images/0.png}, ...]``, each pose file holding ``x, y, z, qx, qy, qz, qw``; paths relative to the
    ``cal_data.yaml``; its ``target_finder`` gives the circle-grid target.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from peghole import spatial
from peghole.errors import CalibrationError
from peghole.sensors.camera import Intrinsics

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
FORMAT_VERSION = 1


# --- poses as YAML -------------------------------------------------------------------------------
def pose_to_dict(T: np.ndarray) -> dict[str, list[float]]:
    T = spatial.check_transform(T)
    return {"translation_m": [float(x) for x in T[:3, 3]],
            "quaternion_xyzw": [float(x) for x in Rotation.from_matrix(T[:3, :3]).as_quat()]}


def pose_from_dict(d: Mapping[str, Any], where: str) -> np.ndarray:
    try:
        t = np.asarray(d["translation_m"], np.float64).reshape(3)
        q = np.asarray(d["quaternion_xyzw"], np.float64).reshape(4)
    except (KeyError, TypeError, ValueError) as e:
        raise CalibrationError(f"{where}: a pose needs translation_m [x, y, z] and quaternion_xyzw [qx, qy, qz, qw] "
                               f"({e})") from None
    return _pose(t, q, where)


def _pose(t: np.ndarray, q: np.ndarray, where: str) -> np.ndarray:
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))):
        raise CalibrationError(f"{where}: the pose has non-finite values")
    n = np.linalg.norm(q)
    if abs(n - 1.0) > 1e-3:
        raise CalibrationError(f"{where}: the quaternion has norm {n:.4f}, not 1; give qx, qy, qz, qw of a unit quaternion")
    if np.linalg.norm(t) > 5.0:
        raise CalibrationError(f"{where}: translation {t} is {np.linalg.norm(t):.1f} from the base; lengths are metres "
                               "— convert millimetres")
    return spatial.transform_from(Rotation.from_quat(q / n).as_matrix(), t)


# --- calibration files -----------------------------------------------------------------------------
@dataclass
class Calibration:
    """What a calibration file holds: the mount and its transform(s), the intrinsics and lens,
    and the figures (numbers) the calibration reported."""

    intrinsics: Intrinsics | None
    dist: np.ndarray | None
    mount: str | None = None
    method: str | None = None
    X: np.ndarray | None = None
    Y: np.ndarray | None = None
    figures: dict[str, Any] = field(default_factory=dict)
    samples: list[str] = field(default_factory=list)
    intrinsics_info: dict[str, Any] = field(default_factory=dict)

    @property
    def T_flange_cam(self) -> np.ndarray:
        if self.mount != "in-hand" or self.X is None:
            raise CalibrationError(f"the calibration file holds {self.mount or 'no'} hand-eye; T_flange_cam needs an "
                                   "eye-in-hand calibration (peghole calibrate hand-eye --mount in-hand)")
        return self.X.copy()

    @property
    def T_base_cam(self) -> np.ndarray:
        if self.mount != "to-hand" or self.X is None:
            raise CalibrationError(f"the calibration file holds {self.mount or 'no'} hand-eye; a fixed T_base_cam needs "
                                   "an eye-to-hand calibration (peghole calibrate hand-eye --mount to-hand)")
        return self.X.copy()


def _x_name(mount: str) -> tuple[str, str]:
    return ("T_flange_cam", "T_base_target") if mount == "in-hand" else ("T_base_cam", "T_flange_target")


def intrinsics_to_dict(K: Intrinsics, dist: np.ndarray, **info: Any) -> dict[str, Any]:
    d = {"width_px": int(K.width), "height_px": int(K.height), "fx_px": float(K.fx), "fy_px": float(K.fy),
         "cx_px": float(K.cx), "cy_px": float(K.cy),
         "dist_k1_k2_p1_p2_k3": [float(x) for x in np.asarray(dist, float).ravel()[:5]]}
    d.update(_plain(info))
    return d


def save_calibration(path: str | Path, *, intrinsics: Intrinsics | None, dist: np.ndarray | None,
                     mount: str | None = None, method: str | None = None, X: np.ndarray | None = None,
                     Y: np.ndarray | None = None, figures: Mapping[str, Any] | None = None,
                     samples: list[str] | None = None, intrinsics_info: Mapping[str, Any] | None = None) -> Path:
    """Write a calibration file (format in the module docstring)."""
    doc: dict[str, Any] = {"peghole_calibration": FORMAT_VERSION}
    if mount is not None:
        if X is None:
            raise CalibrationError("a hand-eye calibration file needs X")
        x_name, y_name = _x_name(mount)
        doc.update({"mount": mount, "method": method, x_name: pose_to_dict(X)})
        if Y is not None:
            doc[y_name] = pose_to_dict(Y)
    if intrinsics is not None:
        doc["intrinsics"] = intrinsics_to_dict(intrinsics, np.zeros(5) if dist is None else dist,
                                               **dict(intrinsics_info or {}))
    doc["figures"] = _plain(dict(figures or {}))
    if samples is not None:
        doc["samples"] = list(samples)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(doc, sort_keys=False, allow_unicode=True))
    return path


def load_calibration(path: str | Path) -> Calibration:
    """Read a calibration file: ``.T_flange_cam`` (eye-in-hand) or ``.T_base_cam`` (eye-to-hand),
    ``.intrinsics`` and ``.dist`` — what the assembly cycle needs."""
    from peghole.config import read_yaml

    path = Path(path)
    doc = read_yaml(path, CalibrationError, "calibration file", f"; run `peghole calibrate hand-eye --out {path}`")
    if not isinstance(doc, dict) or doc.get("peghole_calibration") != FORMAT_VERSION:
        raise CalibrationError(f"{path} is not a peghole calibration file (no 'peghole_calibration: {FORMAT_VERSION}')")
    known = {"peghole_calibration", "mount", "method", "intrinsics", "figures", "samples",
             "T_flange_cam", "T_base_target", "T_base_cam", "T_flange_target"}
    extra = set(doc) - known
    if extra:
        raise CalibrationError(f"{path}: unknown keys {sorted(extra)}")
    intr, dist, info = None, None, {}
    if "intrinsics" in doc:
        d = dict(doc["intrinsics"])
        try:
            intr = Intrinsics(int(d.pop("width_px")), int(d.pop("height_px")), float(d.pop("fx_px")),
                              float(d.pop("fy_px")), float(d.pop("cx_px")), float(d.pop("cy_px")))
            dist = np.asarray(d.pop("dist_k1_k2_p1_p2_k3"), np.float64).reshape(5)
        except (KeyError, TypeError, ValueError) as e:
            raise CalibrationError(f"{path}: intrinsics need width_px, height_px, fx_px, fy_px, cx_px, cy_px and "
                                   f"dist_k1_k2_p1_p2_k3 ({e})") from None
        info = d
    mount = doc.get("mount")
    X = Y = None
    if mount is not None:
        if mount not in ("in-hand", "to-hand"):
            raise CalibrationError(f"{path}: mount {mount!r} must be in-hand or to-hand")
        x_name, y_name = _x_name(mount)
        if x_name not in doc:
            raise CalibrationError(f"{path}: an {mount} calibration needs {x_name}")
        X = pose_from_dict(doc[x_name], f"{path}:{x_name}")
        if y_name in doc:
            Y = pose_from_dict(doc[y_name], f"{path}:{y_name}")
    return Calibration(intr, dist, mount, doc.get("method"), X, Y, doc.get("figures") or {},
                       list(doc.get("samples") or []), info)


def _plain(x: Any) -> Any:
    """numpy scalars/arrays -> plain Python for YAML/JSON."""
    if isinstance(x, Mapping):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return _plain(x.tolist())
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    return x


# --- real data sets --------------------------------------------------------------------------------
def load_images(folder: str | Path) -> dict[str, np.ndarray]:
    """Every image in ``folder`` as 8-bit arrays, keyed by file name (sorted naturally)."""
    import cv2

    folder = Path(folder)
    if not folder.is_dir():
        raise CalibrationError(f"image folder {folder} not found")
    files = sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES), key=_natural)
    if not files:
        raise CalibrationError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {folder}")
    out = {}
    for p in files:
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise CalibrationError(f"cannot read image {p}")
        if img.dtype != np.uint8:
            img = cv2.convertScaleAbs(img, alpha=255.0 / max(1.0, float(img.max())))
        out[p.name] = img
    return out


def _natural(p: Path):
    import re

    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]


def load_robot_poses(path: str | Path) -> dict[str, np.ndarray]:
    """``T_base_flange`` per image name from a YAML, CSV or rct ``cal_data.yaml`` file."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"robot-pose file {path} not found")
    if path.suffix.lower() == ".csv":
        return _poses_csv(path)
    doc = yaml.safe_load(path.read_text())
    if isinstance(doc, dict) and "data" in doc:
        return load_rct(path)[1]
    if not isinstance(doc, dict) or not isinstance(doc.get("poses"), list):
        raise CalibrationError(f"{path}: expected 'poses: [{{image, translation_m, quaternion_xyzw}}, ...]' "
                               "(or an rct cal_data.yaml with 'data:')")
    out: dict[str, np.ndarray] = {}
    for i, entry in enumerate(doc["poses"]):
        if not isinstance(entry, dict) or "image" not in entry:
            raise CalibrationError(f"{path}: poses[{i}] needs an 'image' name")
        name = Path(str(entry["image"])).name
        if name in out:
            raise CalibrationError(f"{path}: image {name} has two poses")
        out[name] = pose_from_dict(entry, f"{path}: poses[{i}] ({name})")
    return out


def _poses_csv(path: Path) -> dict[str, np.ndarray]:
    cols = ["image", "x_m", "y_m", "z_m", "qx", "qy", "qz", "qw"]
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames is None or [c.strip() for c in reader.fieldnames] != cols:
            raise CalibrationError(f"{path}: the CSV header must be {','.join(cols)}, got {reader.fieldnames}")
        out = {}
        for i, row in enumerate(reader, start=2):
            try:
                t = np.array([float(row["x_m"]), float(row["y_m"]), float(row["z_m"])])
                q = np.array([float(row[c]) for c in ("qx", "qy", "qz", "qw")])
            except (TypeError, ValueError) as e:
                raise CalibrationError(f"{path}:{i}: not a number ({e})") from None
            name = Path(row["image"].strip()).name
            if name in out:
                raise CalibrationError(f"{path}:{i}: image {name} has two poses")
            out[name] = _pose(t, q, f"{path}:{i} ({name})")
    return out


def save_robot_poses(path: str | Path, poses: Mapping[str, np.ndarray]) -> Path:
    """Write poses in the YAML format above (``.csv``: the CSV format)."""
    path = Path(path)
    if path.suffix.lower() == ".csv":
        with path.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["image", "x_m", "y_m", "z_m", "qx", "qy", "qz", "qw"])
            for name, T in poses.items():
                d = pose_to_dict(T)
                w.writerow([name, *d["translation_m"], *d["quaternion_xyzw"]])
        return path
    path.write_text(yaml.safe_dump({"poses": [{"image": n, **pose_to_dict(T)} for n, T in poses.items()]},
                                   sort_keys=False))
    return path


def load_rct(cal_data: str | Path):
    """An rct (ROS-Industrial calibration) data set: images keyed by file name, ``T_base_flange``
    per image (the pose files' x, y, z, qx, qy, qz, qw), and the circle-grid target of its
    ``target_finder`` (spacing in metres)."""
    import cv2

    from peghole.calibration.targets import CircleGridTarget

    cal_data = Path(cal_data)
    if cal_data.is_dir():
        cal_data = cal_data / "cal_data.yaml"
    if not cal_data.is_file():
        raise CalibrationError(f"rct data file {cal_data} not found")
    root = cal_data.parent
    doc = yaml.safe_load(cal_data.read_text())
    images: dict[str, np.ndarray] = {}
    poses: dict[str, np.ndarray] = {}
    for i, entry in enumerate(doc.get("data") or []):
        img_path, pose_path = root / entry["image"], root / entry["pose"]
        name = Path(entry["image"]).name
        if not pose_path.is_file():
            raise CalibrationError(f"{cal_data}: data[{i}] pose file {pose_path} not found")
        p = yaml.safe_load(pose_path.read_text())
        try:
            poses[name] = _pose(np.array([p["x"], p["y"], p["z"]], float),
                                np.array([p["qx"], p["qy"], p["qz"], p["qw"]], float), str(pose_path))
        except KeyError as e:
            raise CalibrationError(f"{pose_path}: an rct pose needs x, y, z, qx, qy, qz, qw (missing {e})") from None
        img = cv2.imread(str(img_path), cv2.IMREAD_UNCHANGED) if img_path.is_file() else None
        if img is None:
            raise CalibrationError(f"{cal_data}: data[{i}] image {img_path} is missing or unreadable")
        images[name] = img
    tf = doc.get("target_finder") or {}
    target = None
    if tf.get("type") == "ModifiedCircleGridTargetFinder":
        pitch = float(tf["spacing"])
        cd = tf.get("circle_detector_params") or {}
        target = CircleGridTarget(cols=int(tf["cols"]), rows=int(tf["rows"]), pitch_m=pitch,
                                  dot_diameter_m=0.5 * pitch, origin_dot_diameter_m=pitch,
                                  min_area_px=float(cd.get("minArea", 25.0)), max_area_px=float(cd.get("maxArea", 5000.0)),
                                  min_convexity=float(cd.get("minConvexity", 0.95)))
    return images, poses, target


def match_images_and_poses(images: Mapping[str, np.ndarray], poses: Mapping[str, np.ndarray],
                           images_src: str = "images", poses_src: str = "robot poses") -> list[str]:
    """The image names that have a pose; any image without a pose or pose without an image is an
    error that names them (a count mismatch usually means a skipped or doubled capture)."""
    no_pose = [n for n in images if n not in poses]
    no_img = [n for n in poses if n not in images]
    if no_pose or no_img:
        raise CalibrationError(
            f"{len(images)} images in {images_src} but {len(poses)} poses in {poses_src}; images without a pose: "
            f"{no_pose or 'none'}; poses without an image: {no_img or 'none'}. Each image needs the robot pose "
            "it was taken at, keyed by its file name")
    return list(images)


def plot_report(rep, path: str | Path) -> Path:
    """The figures of a hand-eye calibration as a PNG: (a) each sample's deviation ‖p_i − p̄‖ of
    eq. 3 with all samples and after the filtering (as seed 002 Fig. 14), removed samples marked;
    (b) E of every method before and after filtering."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from peghole.calibration import handeye as he

    best = rep.methods[rep.method.split("+")[0]]
    P = he.target_centre(next(iter(rep.detections.values())).object_points)
    _, dev_raw = he.reprojection_error(best.solution.X, rep.T_base_flange, rep.T_cam_target, rep.mount, P)
    dev_f = np.array([rep.deviation_m[n] for n in rep.names])
    x = np.arange(len(rep.names))
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.2))
    bars = ax[0].bar(x - 0.2, dev_raw * 1e3, 0.4, label=f"all samples (E = {best.E_m * 1e3:.3f} mm)")
    ax[0].bar(x + 0.2, dev_f * 1e3, 0.4, label=f"filtered (E = {rep.E_m * 1e3:.3f} mm)")
    for i, n in enumerate(rep.names):
        if n in rep.removed:  # the mark sits on the sample's own (all-samples) bar
            bars[i].set(edgecolor="red", linewidth=1.2, hatch="///")
            ax[0].annotate("removed", (x[i] - 0.2, dev_raw[i] * 1e3), xytext=(0, 2), textcoords="offset points",
                           ha="center", va="bottom", rotation=90, fontsize=7, color="red")
    ax[0].set_xticks(x, rep.names, rotation=90, fontsize=6)
    ax[0].set_ylabel("‖p_i − p̄‖ (mm)")
    ax[0].set_yscale("log")
    lo, hi = ax[0].get_ylim()
    ax[0].set_ylim(lo, hi * 3.0)  # room above the tallest bar for its mark
    ax[0].set_title(f"(a) sample deviation, {best.method}", pad=22)
    from matplotlib.patches import Patch

    handles = [Patch(color="C0", label=f"all samples (E = {best.E_m * 1e3:.3f} mm)"),
               Patch(color="C1", label=f"filtered (E = {rep.E_m * 1e3:.3f} mm)")]
    if rep.removed:
        handles.append(Patch(facecolor="C0", edgecolor="red", hatch="///", label="removed by the filtering"))
    ax[0].legend(handles=handles, fontsize=8, loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=3,
                 frameon=False)  # above the bars, never on one
    ms = list(rep.methods)
    xm = np.arange(len(ms))
    ax[1].bar(xm - 0.2, [rep.methods[m].E_m * 1e3 for m in ms], 0.4, label="all samples")
    ax[1].bar(xm + 0.2, [rep.methods[m].E_filtered_m * 1e3 for m in ms], 0.4, label="filtered")
    ax[1].set_xticks(xm, ms)
    ax[1].set_yscale("log")
    ax[1].set_ylabel("E (mm)")
    ax[1].set_title("(b) reprojection error E (seed 002 eq. 3)", pad=22)
    ax[1].legend(fontsize=8, loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=2, frameon=False)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
