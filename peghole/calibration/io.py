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
    arm_kinematics:                # with --arm-kinematics: the arm's own geometry (calibration.arm_kinematics)
      joint_zero_offset_deg: [7]   # true angle = reading − offset
      link_offset_mm: [[dx, dy, dz] x 7]   # each body's offset in its parent, added to the FR3's
      figures: {rms_px, rms_px_nominal, sigma_joint_deg, ...}

**Real data** for ``peghole calibrate ... --images DIR --robot-poses FILE``:

* ``DIR`` holds the images (``.png``, ``.jpg``, ``.jpeg``, ``.bmp``, ``.tif``); each is named by its
  file name;
* ``FILE`` gives, per image, the flange pose in the robot base frame (``T_base_flange``: what the
  robot reports for its flange / tool0 when the image was taken), metres and a unit quaternion:

  - YAML: ``poses: [{image: img_00.png, translation_m: [x, y, z], quaternion_xyzw: [qx, qy, qz, qw]}, ...]``;
    each entry may also hold ``joints_rad: [q1, ..., q7]``, the joint readings there (what
    ``--arm-kinematics`` calibrates the arm's geometry from)
  - CSV with the header ``image,x_m,y_m,z_m,qx,qy,qz,qw``
  - ROS-Industrial calibration (rct) ``cal_data.yaml``: ``data: [{pose: poses/0.yaml, image:
    images/0.png}, ...]``, each pose file holding ``x, y, z, qx, qy, qz, qw``; paths relative to the
    ``cal_data.yaml``; its ``target_finder`` gives the circle-grid target.

**Pose pairs** for ``peghole calibrate hand-eye --robot-poses FILE --target-poses FILE`` (no
images; ``load_pose_file``, ``pair_pose_tables``): one pose a line (CSV, also ``;`` or spaces,
``#`` comments) or a YAML list, each a 4x4 matrix row by row (16 numbers, or 12 for its top 3x4),
x y z + a unit quaternion (``--pose-format xyz-qwxyz`` or ``xyz-qxyzw``; a CSV header with
``qw`` before ``qx`` says w first), or x y z + a rotation vector in radians (``xyz-rotvec``);
translations in ``--units`` m or mm. Stations are paired by a name column (``name``, ``image``,
``station``) when both files have one, else by order. Which way a file's poses go is an option
(``--robot-convention base-flange|flange-base``, ``--target-convention cam-target|target-cam``),
checked by the loop residual. Rotations off orthonormal by up to 1e-3 (rounded text: a 6-decimal
file is ~1e-6 off) are orthonormalized with a warning, worse ones refused with the figure.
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
    arm_kinematics: Any = None  # robots.kinematic_errors.ArmKinematics, when the file holds the arm's geometry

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
                     samples: list[str] | None = None, intrinsics_info: Mapping[str, Any] | None = None,
                     arm_kinematics=None, arm_figures: Mapping[str, Any] | None = None) -> Path:
    """Write a calibration file (format in the module docstring). ``arm_kinematics``: the arm's
    calibrated geometry (``ArmKinematics``), written as offsets from the FR3's nominal one."""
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
    if arm_kinematics is not None:
        from peghole.robots.kinematic_errors import ArmKinematics

        nom = ArmKinematics.nominal()
        doc["arm_kinematics"] = {
            "joint_zero_offset_deg": [float(v) for v in np.degrees(arm_kinematics.joint_ref - nom.joint_ref)],
            "link_offset_mm": [[float(v) for v in row] for row in (arm_kinematics.body_pos - nom.body_pos) * 1e3],
            "figures": _plain(dict(arm_figures or {}))}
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
             "T_flange_cam", "T_base_target", "T_base_cam", "T_flange_target", "arm_kinematics"}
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
    kin = _arm_kinematics(doc["arm_kinematics"], path) if "arm_kinematics" in doc else None
    return Calibration(intr, dist, mount, doc.get("method"), X, Y, doc.get("figures") or {},
                       list(doc.get("samples") or []), info, kin)


def _arm_kinematics(d: Any, path: Path):
    """The file's arm geometry: the FR3's nominal one with the stored offsets."""
    from peghole.robots.kinematic_errors import ArmKinematics

    try:
        dq = np.radians(np.asarray(d["joint_zero_offset_deg"], np.float64).reshape(7))
        dp = np.asarray(d["link_offset_mm"], np.float64).reshape(7, 3) * 1e-3
    except (KeyError, TypeError, ValueError) as e:
        raise CalibrationError(f"{path}: arm_kinematics needs joint_zero_offset_deg (7 numbers) and link_offset_mm "
                               f"(7 x 3) ({e})") from None
    if not (np.isfinite(dq).all() and np.isfinite(dp).all()):
        raise CalibrationError(f"{path}: arm_kinematics holds a non-finite number")
    if np.abs(np.degrees(dq)).max() > 1.0 or np.abs(dp).max() > 0.005:
        raise CalibrationError(f"{path}: arm_kinematics offsets of {np.abs(np.degrees(dq)).max():.3f} deg / "
                               f"{np.abs(dp).max() * 1e3:.2f} mm are beyond any FR3's calibration (1 deg, 5 mm): "
                               "is this the right file?")
    nom = ArmKinematics.nominal()
    return ArmKinematics(nom.body_pos + dp, nom.body_quat.copy(), nom.joint_ref + dq)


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


def load_joint_readings(path: str | Path) -> dict[str, np.ndarray]:
    """The joint readings (7,) rad per image name from a robot-pose YAML's ``joints_rad`` entries."""
    path = Path(path)
    if path.suffix.lower() == ".csv":
        raise CalibrationError(f"{path}: joint readings come from the YAML pose format's joints_rad entries; "
                               "write the poses as YAML")
    doc = yaml.safe_load(path.read_text()) if path.is_file() else None
    entries = doc.get("poses") if isinstance(doc, dict) else None
    if not isinstance(entries, list):
        raise CalibrationError(f"{path}: no 'poses:' list to read joints_rad from")
    out = {}
    for i, e in enumerate(entries):
        if not isinstance(e, dict) or "joints_rad" not in e:
            raise CalibrationError(f"{path}: poses[{i}] has no joints_rad (7 joint readings, rad): the arm's "
                                   "geometry is calibrated from the joint readings at every station")
        try:
            q = np.asarray(e["joints_rad"], np.float64).reshape(7)
        except (TypeError, ValueError):
            raise CalibrationError(f"{path}: poses[{i}] joints_rad must be 7 numbers (rad)") from None
        if not np.isfinite(q).all() or np.abs(q).max() > 2 * np.pi:
            raise CalibrationError(f"{path}: poses[{i}] joints_rad {q.tolist()} are not joint angles in radians")
        out[Path(str(e["image"])).name] = q
    return out


def save_robot_poses(path: str | Path, poses: Mapping[str, np.ndarray],
                     joints: Mapping[str, np.ndarray] | None = None) -> Path:
    """Write poses in the YAML format above (``.csv``: the CSV format); ``joints``: each image's
    joint readings (rad) as ``joints_rad`` (YAML only)."""
    path = Path(path)
    if path.suffix.lower() == ".csv":
        with path.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["image", "x_m", "y_m", "z_m", "qx", "qy", "qz", "qw"])
            for name, T in poses.items():
                d = pose_to_dict(T)
                w.writerow([name, *d["translation_m"], *d["quaternion_xyzw"]])
        return path
    entries = []
    for n, T in poses.items():
        e = {"image": n, **pose_to_dict(T)}
        if joints is not None and n in joints:
            e["joints_rad"] = [float(v) for v in np.asarray(joints[n]).ravel()]
        entries.append(e)
    path.write_text(yaml.safe_dump({"poses": entries}, sort_keys=False))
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


# --- recorded pose pairs (hand-eye without images) -----------------------------------------------
#: how the numbers of one pose are laid out: a 4x4 matrix row by row (16, or 12 for its top 3x4),
#: translation + unit quaternion in either order, or translation + rotation vector (radians)
POSE_FORMATS = ("auto", "matrix", "xyz-qxyzw", "xyz-qwxyz", "xyz-rotvec")
#: |R Rᵀ − I| up to this is rounding (a 6-decimal text file: ~1e-6) and is orthonormalized with a
#: warning; beyond it the matrix is refused
ORTHONORMAL_TOL = 1e-3
UNITS = {"m": 1.0, "mm": 1e-3}
_NAME_KEYS = ("name", "image", "station", "id", "stamp", "frame")


@dataclass
class PoseTable:
    """Poses read from a file: ``names`` (from the file, or ``#0``, ``#1``, ... when it has none),
    ``T`` (M, 4, 4) metres, and the largest orthonormality deviation that was corrected."""

    names: list[str]
    T: np.ndarray
    source: str
    named: bool = True
    max_orthonormal_deviation: float = 0.0


def orthonormalize_rotation(R: np.ndarray, where: str, tol: float = ORTHONORMAL_TOL) -> tuple[np.ndarray, float]:
    """The nearest rotation (SVD) to a near-orthonormal R and the deviation max(|R Rᵀ − I|,
    |det R − 1|); beyond ``tol`` (or a reflection) a ``CalibrationError`` with the figure."""
    R = np.asarray(R, np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise CalibrationError(f"{where}: the rotation must be a finite 3x3 matrix")
    det = float(np.linalg.det(R))
    dev = max(float(np.abs(R @ R.T - np.eye(3)).max()), abs(det - 1.0))
    if det <= 0:
        raise CalibrationError(f"{where}: the rotation has determinant {det:.4f} (a reflection, not a rotation); "
                               "check the matrix's sign and axis order")
    if dev > tol:
        raise CalibrationError(f"{where}: the rotation is {dev:.2g} from orthonormal (max |R Rᵀ − I|), beyond the "
                               f"{tol:g} that rounding explains; check the matrix (row/column order, a typo)")
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt, dev


def pose_from_numbers(v, fmt: str, where: str, scale: float = 1.0) -> tuple[np.ndarray, float]:
    """One pose from its numbers in ``fmt`` (not ``auto``), translations times ``scale`` (to m).
    Returns (T (4, 4), the orthonormality deviation corrected)."""
    v = np.asarray(v, np.float64).ravel()
    if not np.all(np.isfinite(v)):
        raise CalibrationError(f"{where}: the pose has non-finite values")
    need = {"matrix": (16, 12), "xyz-qxyzw": (7,), "xyz-qwxyz": (7,), "xyz-rotvec": (6,)}[fmt]
    if len(v) not in need:
        raise CalibrationError(f"{where}: {fmt} needs {' or '.join(map(str, need))} numbers, got {len(v)}")
    if fmt == "matrix":
        M = v.reshape(-1, 4)
        if len(M) == 4 and np.abs(M[3] - [0, 0, 0, 1]).max() > 1e-6:
            raise CalibrationError(f"{where}: the 4x4 matrix's last row is {M[3].tolist()}, not [0, 0, 0, 1]; "
                                   "the matrix may be transposed (column-major) — give it row by row")
        R, dev = orthonormalize_rotation(M[:3, :3], where)
        return spatial.transform_from(R, M[:3, 3] * scale), dev
    t = v[:3] * scale
    if fmt == "xyz-rotvec":
        return spatial.transform_from(Rotation.from_rotvec(v[3:6]).as_matrix(), t), 0.0
    q = v[3:7] if fmt == "xyz-qxyzw" else np.roll(v[3:7], -1)  # -> x y z w
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > ORTHONORMAL_TOL:
        raise CalibrationError(f"{where}: the quaternion has norm {n:.4f}, beyond the {ORTHONORMAL_TOL:g} of "
                               f"rounding from 1; with {fmt} the numbers are x y z "
                               f"{'qx qy qz qw' if fmt == 'xyz-qxyzw' else 'qw qx qy qz'}")
    return spatial.transform_from(Rotation.from_quat(q / n).as_matrix(), t), abs(n - 1.0)


def _format_from_header(cols: list[str]) -> str | None:
    """The pose format a CSV header spells (quaternion order from its column names)."""
    c = [x.strip().lower() for x in cols]
    q = [k for k in c if k in ("qw", "qx", "qy", "qz", "w")]
    if len(q) == 4:
        return "xyz-qwxyz" if q[0] in ("qw", "w") else "xyz-qxyzw"
    if any(k.startswith(("rotvec", "rvec", "rv")) for k in c):
        return "xyz-rotvec"
    if sum(k.startswith(("m", "r", "t")) and k[-2:].isdigit() for k in c) >= 12:
        return "matrix"
    return None


def _resolve_format(fmt: str, n: int, header_fmt: str | None, where: str) -> str:
    if fmt not in POSE_FORMATS:
        raise CalibrationError(f"pose format {fmt!r}; use one of {', '.join(POSE_FORMATS)}")
    if fmt != "auto":
        return fmt
    if header_fmt is not None:
        return header_fmt
    if n in (16, 12):
        return "matrix"
    if n == 7:
        raise CalibrationError(f"{where}: 7 numbers per pose are x y z and a quaternion, but the file does not say "
                               "its order; pass --pose-format xyz-qwxyz (w first) or xyz-qxyzw (w last)")
    if n == 6:
        raise CalibrationError(f"{where}: 6 numbers per pose could be x y z + a rotation vector or + Euler angles; "
                               "pass --pose-format xyz-rotvec for a rotation vector in radians (Euler angles: "
                               "convert them to a matrix or quaternion first)")
    raise CalibrationError(f"{where}: {n} numbers per pose; a pose is 16 (4x4 row by row), 12 (3x4), 7 (x y z + "
                           "quaternion) or 6 (x y z + rotation vector)")


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def parse_pose_csv(text: str, fmt: str = "auto", units: str = "m", where: str = "poses") -> PoseTable:
    """Poses from CSV text: one pose a line, comma-, semicolon- or space-separated, an optional
    header (its column names may state the quaternion order: ``qw`` before ``qx`` = w first) and
    an optional non-numeric name column; ``#`` starts a comment."""
    scale = _unit_scale(units)
    rows = []
    for ln, line in enumerate(text.splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if line:
            sep = "," if "," in line else (";" if ";" in line else None)
            rows.append((ln, [c.strip() for c in line.split(sep)]))
    if not rows:
        raise CalibrationError(f"{where}: no poses")
    header = None
    if not any(_is_number(c) for c in rows[0][1]) or sum(_is_number(c) for c in rows[0][1]) < len(rows[0][1]) - 1:
        header = rows.pop(0)[1]
    entries = []
    for ln, cells in rows:
        nums = [c for c in cells if _is_number(c)]
        names = [c for c in cells if not _is_number(c)]
        if len(names) > 1:
            raise CalibrationError(f"{where}:{ln}: more than one non-numeric field {names}")
        entries.append((f"{where}:{ln}", names[0] if names else None, [float(c) for c in nums]))
    hdr_fmt = None
    if header is not None:
        hdr_fmt = _format_from_header([h for h in header if h.lower() not in _NAME_KEYS])
    return _table(entries, fmt, hdr_fmt, scale, where)


def _unit_scale(units: str) -> float:
    if units not in UNITS:
        raise CalibrationError(f"units {units!r}; use m or mm")
    return UNITS[units]


def _table(entries, fmt: str, hdr_fmt: str | None, scale: float, where: str) -> PoseTable:
    counts = {len(v) for _, _, v in entries}
    if len(counts) > 1:
        raise CalibrationError(f"{where}: the poses have different counts of numbers {sorted(counts)}")
    f = _resolve_format(fmt, counts.pop(), hdr_fmt, where)
    Ts, devs = [], []
    for w, _, v in entries:
        T, d = pose_from_numbers(v, f, w, scale)
        Ts.append(T)
        devs.append(d)
    named = all(n is not None for _, n, _ in entries)
    names = [str(n) for _, n, _ in entries] if named else [f"#{i}" for i in range(len(entries))]
    if named and len(set(names)) < len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise CalibrationError(f"{where}: names given twice: {dup}")
    return PoseTable(names, np.array(Ts), where, named, max(devs))


def parse_pose_yaml(doc: Any, fmt: str = "auto", units: str = "m", where: str = "poses") -> PoseTable:
    """Poses from a YAML document: a list (or ``poses:`` list) whose items are a 4x4 matrix, a flat
    list of numbers (as a CSV line), or a mapping with an optional name (``name``/``image``/
    ``station``) and ``matrix``, or ``translation`` (``translation_m``, ``xyz``) with
    ``quaternion_xyzw``, ``quaternion_wxyz`` or ``rotvec`` (radians), or rct's x y z qx qy qz qw."""
    scale = _unit_scale(units)
    items = doc.get("poses") if isinstance(doc, dict) else doc
    if not isinstance(items, list) or not items:
        raise CalibrationError(f"{where}: expected a list of poses (or 'poses: [...]')")
    entries, key_fmt = [], set()
    for i, it in enumerate(items):
        w = f"{where}: poses[{i}]"
        name = None
        if isinstance(it, dict):
            name = next((it[k] for k in _NAME_KEYS if k in it), None)
            nums, kf = _yaml_pose_numbers(it, w)
            key_fmt.add(kf)
        elif isinstance(it, list):
            nums, kf = it, None
        else:
            raise CalibrationError(f"{w}: a pose is a matrix, a list of numbers or a mapping, got {type(it).__name__}")
        try:
            nums = [float(x) for x in np.asarray(nums, np.float64).ravel()]
        except (TypeError, ValueError) as e:
            raise CalibrationError(f"{w}: not numbers ({e})") from None
        entries.append((w, name, nums))
    kf = key_fmt.pop() if len(key_fmt) == 1 else None
    return _table(entries, fmt if kf is None or fmt != "auto" else kf, None, scale, where)


def _yaml_pose_numbers(it: Mapping[str, Any], where: str):
    if "matrix" in it:
        return it["matrix"], "matrix"
    if all(k in it for k in ("x", "y", "z", "qx", "qy", "qz", "qw")):
        return [it[k] for k in ("x", "y", "z", "qx", "qy", "qz", "qw")], "xyz-qxyzw"
    t = next((it[k] for k in ("translation", "translation_m", "xyz", "position") if k in it), None)
    if t is None:
        raise CalibrationError(f"{where}: a pose mapping needs 'matrix', or 'translation' with a rotation")
    for k, f in (("quaternion_xyzw", "xyz-qxyzw"), ("quaternion_wxyz", "xyz-qwxyz"), ("rotvec", "xyz-rotvec"),
                 ("rotation_vector", "xyz-rotvec")):
        if k in it:
            return list(t) + list(it[k]), f
    if "quaternion" in it:
        return list(t) + list(it["quaternion"]), None
    raise CalibrationError(f"{where}: a translation needs quaternion_xyzw, quaternion_wxyz or rotvec beside it")


def load_pose_file(path: str | Path, fmt: str = "auto", units: str = "m") -> PoseTable:
    """A pose file (``.csv``/``.txt``: ``parse_pose_csv``; ``.yaml``/``.yml``/``.json``:
    ``parse_pose_yaml``), translations in ``units``. Orthonormalized rotations are warned about."""
    from peghole.calibration.diagnostics import warn

    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"pose file {path} not found")
    if path.suffix.lower() in (".yaml", ".yml", ".json"):
        try:
            doc = yaml.safe_load(path.read_text())
        except yaml.YAMLError as e:
            raise CalibrationError(f"{path}: not valid YAML ({e})") from None
        tab = parse_pose_yaml(doc, fmt, units, str(path))
    else:
        tab = parse_pose_csv(path.read_text(), fmt, units, str(path))
    if tab.max_orthonormal_deviation > 1e-9:
        warn(f"{path}: rotations orthonormalized (largest deviation {tab.max_orthonormal_deviation:.1e}, within "
             f"the {ORTHONORMAL_TOL:g} tolerance of rounded text)")
    return tab


def check_pose_units(tab: PoseTable, what: str, units: str, option: str = "--units") -> None:
    """Refuse translations whose size says the unit is wrong: a median beyond 10 m (millimetres
    read as metres) or below 5 mm (metres read as millimetres) for ``what`` (robot flange
    positions or camera-target distances, both a few dm to m)."""
    med = float(np.median(np.linalg.norm(tab.T[:, :3, 3], axis=1)))
    if med > 10.0:
        raise CalibrationError(f"{tab.source}: the {what} translations have a median length of {med:.1f} m read as "
                               f"{units}; they look like millimetres: pass {option} mm")
    if med < 0.005:
        raise CalibrationError(f"{tab.source}: the {what} translations have a median length of {med * 1e3:.3f} mm "
                               f"read as {units}; they look like metres: pass {option} m")


def pair_pose_tables(robot: PoseTable, target: PoseTable) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Robot and target poses matched by name (when both files name them) or else by order;
    a mismatch names what is missing."""
    if robot.named and target.named:
        rn, tn = set(robot.names), set(target.names)
        if rn != tn:
            raise CalibrationError(f"{robot.source} and {target.source} name different stations: only robot "
                                   f"{sorted(rn - tn)[:10] or 'none'}, only target {sorted(tn - rn)[:10] or 'none'}")
        ti = {n: i for i, n in enumerate(target.names)}
        return list(robot.names), robot.T, target.T[[ti[n] for n in robot.names]]
    if len(robot.T) != len(target.T):
        raise CalibrationError(f"{len(robot.T)} robot poses in {robot.source} but {len(target.T)} target poses in "
                               f"{target.source}; without names in both files they are paired by order")
    names = robot.names if robot.named else target.names
    return list(names), robot.T, target.T
