"""Hand–eye from recorded pose pairs (no images), robot-world-hand-eye AX = ZB, the chain
refinement after the closed forms, and 180°-symmetric chessboards.

Synthetic stations have a known X and Y (``handeye.synthetic_stations``: a 9x6 grid 25 mm apart
seen from 0.35–0.6 m, 0.2 px pixel noise, the robot's report off by 0.2 mm / 0.02° per axis);
the real ones are ROS-Industrial's "test_set_10x10" (found as in test_calibration_real.py).
"""

import json
import warnings

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from peghole import spatial
from peghole.calibration import handeye as he
from peghole.calibration import io
from peghole.calibration.cli import calibrate_app
from peghole.calibration.diagnostics import CalibrationWarning
from peghole.calibration.pipeline import HandEyeConfig, calibrate_hand_eye, calibrate_pose_pairs
from peghole.calibration.targets import ChessboardTarget, Detection
from peghole.errors import CalibrationError


def real_data_root():
    """The lookup of test_calibration_real.py: $PEGHOLE_REAL_DATA or <repo>/../shared/data/real."""
    import os
    from pathlib import Path

    env = os.environ.get("PEGHOLE_REAL_DATA")
    for c in ([Path(env)] if env else []) + [Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"]:
        if (c / "rct_handeye_10x10" / "cal_data.yaml").is_file():
            return c
    return None


ROOT = real_data_root()
runner = CliRunner()
NAMES = [f"st{i:02d}" for i in range(20)]


def _err(T, T_true):
    t, r = he.mount_error(T, T_true)
    return t * 1e3, float(np.degrees(r))


@pytest.fixture(scope="module")
def stations():
    return {m: he.synthetic_stations(np.random.default_rng(5), mount=m, n=20, outliers=2)
            for m in ("in-hand", "to-hand")}


# --- pose files ------------------------------------------------------------------------------------
def _random_poses(n=5, seed=0):
    rng = np.random.default_rng(seed)
    return [spatial.transform_from(Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix(),
                                   rng.uniform(-0.8, 0.8, 3)) for _ in range(n)]


def test_every_pose_format_reads_back():
    Ts = _random_poses()
    q = [Rotation.from_matrix(T[:3, :3]).as_quat() for T in Ts]  # x y z w
    lines = {
        "matrix": [",".join(f"{v:.12f}" for v in T.ravel()) for T in Ts],
        "xyz-qwxyz": [",".join(f"{v:.12f}" for v in [*T[:3, 3], qi[3], *qi[:3]]) for T, qi in zip(Ts, q)],
        "xyz-qxyzw": [",".join(f"{v:.12f}" for v in [*T[:3, 3], *qi]) for T, qi in zip(Ts, q)],
        "xyz-rotvec": [",".join(f"{v:.12f}" for v in [*T[:3, 3], *Rotation.from_matrix(T[:3, :3]).as_rotvec()])
                       for T in Ts]}
    for fmt, ls in lines.items():
        tab = io.parse_pose_csv("\n".join(ls), fmt if fmt != "matrix" else "auto")
        assert np.abs(tab.T - np.array(Ts)).max() < 1e-9, fmt
    # a header states the quaternion order: w first here
    text = "name,x,y,z,qw,qx,qy,qz\n" + "\n".join(f"a{i}," + l for i, l in enumerate(lines["xyz-qwxyz"]))
    tab = io.parse_pose_csv(text)
    assert tab.names == [f"a{i}" for i in range(5)] and np.abs(tab.T - np.array(Ts)).max() < 1e-9
    # YAML: 4x4 matrices, and mappings with a translation in mm and a w-first quaternion
    doc = {"poses": [{"name": f"a{i}", "matrix": T.tolist()} for i, T in enumerate(Ts)]}
    assert np.abs(io.parse_pose_yaml(doc).T - np.array(Ts)).max() < 1e-12
    doc = [{"translation": (T[:3, 3] * 1e3).tolist(), "quaternion_wxyz": [qi[3], *qi[:3]]} for T, qi in zip(Ts, q)]
    assert np.abs(io.parse_pose_yaml(doc, units="mm").T - np.array(Ts)).max() < 1e-12


def test_six_decimal_matrices_are_orthonormalized_and_worse_ones_refused(tmp_path):
    Ts = _random_poses(8, seed=1)
    f = tmp_path / "r.csv"
    f.write_text("\n".join(" ".join(f"{v:.6f}" for v in T.ravel()) for T in Ts))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        tab = io.load_pose_file(f)
    assert any(issubclass(w.category, CalibrationWarning) and "orthonormalized" in str(w.message) for w in caught)
    assert 1e-7 < tab.max_orthonormal_deviation < 1e-5
    for T, Tr in zip(Ts, tab.T):
        assert np.abs(Tr[:3, :3] @ Tr[:3, :3].T - np.eye(3)).max() < 1e-12  # a rotation now
        assert np.abs(Tr - T).max() < 2e-6
    bad = Ts[0].copy()
    bad[0, 1] += 0.01
    with pytest.raises(CalibrationError, match=r"rotation is 0\.0\d+ from orthonormal.*beyond the 0\.001"):
        io.parse_pose_csv(",".join(map(str, bad.ravel())))
    with pytest.raises(CalibrationError, match="--pose-format xyz-qwxyz"):
        io.parse_pose_csv("0.1,0.2,0.3,1,0,0,0")  # 7 numbers, order unstated
    with pytest.raises(CalibrationError, match="transposed"):
        io.parse_pose_csv(",".join(map(str, Ts[0].T.ravel())))


# --- synthetic pose pairs: noise, outliers ---------------------------------------------------------
@pytest.mark.parametrize("mount", ["in-hand", "to-hand"])
@pytest.mark.parametrize("robot_world", [False, True])
def test_pose_pairs_recover_x_and_z_and_remove_the_outliers(stations, mount, robot_world):
    """2 of 20 stations with the robot pose 5 mm / 1° off: the leave-one-out filter on the refined
    loop removes those (and at most one more), each with its reason, and X and Z land within 0.6 mm / 0.15°
    (measured 0.29 mm / 0.026° in-hand, 0.36 mm / 0.099° to-hand); the closed forms on all
    stations are 1–13 mm off."""
    s = stations[mount]
    rep = calibrate_pose_pairs(s.T_base_flange, s.T_cam_target, NAMES, mount, robot_world=robot_world)
    # the outliers go first; to-hand one good station goes too (−12 %, just past the 10 % rule)
    assert list(rep.removal_reasons)[:2] and {NAMES[i] for i in s.outliers} <= set(rep.removal_reasons)
    assert len(rep.removal_reasons) <= len(s.outliers) + 1
    assert all("fell from" in r for r in rep.removal_reasons.values())
    assert set(rep.methods) == set(he.AX_ZB_METHODS if robot_world else he.AX_XB_METHODS)
    tx, rx = _err(rep.result.X, s.X)
    ty, ry = _err(rep.result.Y, s.Y)
    assert tx < 0.6 and rx < 0.15 and ty < 0.6 and ry < 0.15, (tx, rx, ty, ry)
    closed = [_err(p.solution.X, s.X)[0] for p in rep.methods.values()]
    assert min(closed) > 2 * tx
    if not robot_world and mount == "in-hand":  # one start refined; a closed form alone
        one = calibrate_pose_pairs(s.T_base_flange, s.T_cam_target, NAMES, mount, method="refined")
        assert len(one.refined) == 1 and _err(one.result.X, rep.result.X)[0] < 0.05
        park = calibrate_pose_pairs(s.T_base_flange, s.T_cam_target, NAMES, mount, method="park")
        assert park.method == "park" and park.fit is None and np.allclose(park.result.X, rep.methods["park"].solution.X)
        with pytest.raises(CalibrationError, match="with --robot-world"):
            calibrate_pose_pairs(s.T_base_flange, s.T_cam_target, NAMES, mount, method="shah")
    # per station: the removed ones stand out in the result's loop residual
    kept_t = max(rep.station_t_m[n] for n in rep.kept)
    assert all(rep.station_t_m[NAMES[i]] > 2 * kept_t for i in s.outliers)


def test_refined_pose_loop_against_the_closed_forms_over_seeds():
    """No outliers, 8 seeds per mount: the pose-loop refinement (from Park) against the median
    closed form. Measured medians: in-hand 0.43 vs 0.70 mm, 0.070° vs 0.073°; to-hand 0.28 vs
    0.73 mm, 0.047° vs 0.067° — the translation gains, the rotation about holds (PnP's own
    rotation noise limits both)."""
    for mount, t_ratio in (("in-hand", 0.75), ("to-hand", 0.6)):
        cf, ref = [], []
        for seed in range(8):
            s = he.synthetic_stations(np.random.default_rng(100 + seed), mount=mount, n=20)
            sols = [he.solve_hand_eye(s.T_base_flange, s.T_cam_target, mount, m) for m in he.AX_XB_METHODS]
            cf.append(np.median([_err(x.X, s.X) for x in sols], axis=0))
            ref.append(_err(he.refine_pose_loop(sols[1], s.T_base_flange, s.T_cam_target).solution.X, s.X))
        cf, ref = np.median(cf, axis=0), np.median(ref, axis=0)
        assert ref[0] < t_ratio * cf[0] and ref[1] < 1.1 * cf[1], (mount, cf, ref)


# --- the CLI on pose files: units, conventions, exit code 2 ----------------------------------------
def _write_pairs(tmp_path, s, robot_T=None, target_T=None, scale_target=1.0):
    robot_T = s.T_base_flange if robot_T is None else robot_T
    target_T = s.T_cam_target if target_T is None else target_T
    q = [Rotation.from_matrix(T[:3, :3]).as_quat() for T in robot_T]
    rob = tmp_path / "robot.csv"
    rob.write_text("name,x,y,z,qw,qx,qy,qz\n" + "\n".join(
        f"{n},{T[0, 3]:.6f},{T[1, 3]:.6f},{T[2, 3]:.6f},{qi[3]:.8f},{qi[0]:.8f},{qi[1]:.8f},{qi[2]:.8f}"
        for n, T, qi in zip(NAMES, robot_T, q)))
    tgt = tmp_path / "target.yaml"
    mats = []
    for T in target_T:
        T = T.copy()
        T[:3, 3] *= scale_target
        mats.append([[round(float(v), 6) for v in row] for row in T])
    tgt.write_text(yaml.safe_dump({"poses": [{"name": n, "matrix": m} for n, m in zip(NAMES, mats)]}))
    return rob, tgt


def test_cli_pose_pairs_end_to_end(tmp_path, stations):
    s = stations["in-hand"]
    rob, tgt = _write_pairs(tmp_path, s, scale_target=1e3)
    out = tmp_path / "he.json"
    r = runner.invoke(calibrate_app, ["hand-eye", "--robot-poses", str(rob), "--target-poses", str(tgt),
                                      "--target-units", "mm", "--robot-world", "--json", str(out),
                                      "--out", str(tmp_path / "cal.yaml")])
    assert r.exit_code == 0, r.output
    doc = json.loads(out.read_text())
    assert doc["method"].endswith("+refined") and set(doc["methods"]) == {"shah", "li"}
    X = io.pose_from_dict(doc["T_flange_cam"], "X")
    Z = io.pose_from_dict(doc["T_base_target"], "Z")
    assert _err(X, s.X)[0] < 0.6 and _err(X, s.X)[1] < 0.15
    assert _err(Z, s.Y)[0] < 0.6 and _err(Z, s.Y)[1] < 0.15
    assert set(doc["removed"]) >= {NAMES[i] for i in s.outliers}
    assert "removed: without it" in r.output and "orthonormalized" in r.output
    cal = io.load_calibration(tmp_path / "cal.yaml")
    assert np.allclose(cal.T_flange_cam, X, atol=1e-9)


def test_cli_says_which_convention_the_files_look_like(tmp_path, stations):
    s = stations["in-hand"]
    inv = lambda Ts: np.array([spatial.invert(T) for T in Ts])  # noqa: E731
    rob, tgt = _write_pairs(tmp_path, s, robot_T=inv(s.T_base_flange))
    args = ["hand-eye", "--robot-poses", str(rob), "--target-poses", str(tgt)]
    r = runner.invoke(calibrate_app, args)
    msg = " ".join(r.output.split())
    assert r.exit_code == 2
    assert "with the poses as given" in msg and "look like T_flange_base" in msg
    assert "--robot-convention flange-base" in msg
    given, fixed = [float(x) for x in __import__("re").findall(r"([\d.]+) mm /", msg)[:2]]
    assert given > 50 and fixed < 5  # measured 212 mm vs 2.8 mm
    r = runner.invoke(calibrate_app, args + ["--robot-convention", "flange-base", "--json", str(tmp_path / "a.json")])
    assert r.exit_code == 0, r.output
    X = io.pose_from_dict(json.loads((tmp_path / "a.json").read_text())["T_flange_cam"], "X")
    assert _err(X, s.X)[0] < 0.6
    # the target poses inverted (T_target_cam): the other option
    rob, tgt = _write_pairs(tmp_path, s, target_T=inv(s.T_cam_target))
    r = runner.invoke(calibrate_app, ["hand-eye", "--robot-poses", str(rob), "--target-poses", str(tgt)])
    assert r.exit_code == 2 and "--target-convention target-cam" in " ".join(r.output.split())


def test_cli_says_when_the_unit_is_wrong(tmp_path, stations):
    s = stations["to-hand"]
    rob, tgt = _write_pairs(tmp_path, s, scale_target=1e3)  # target poses in mm, read as m
    r = runner.invoke(calibrate_app, ["hand-eye", "--mount", "to-hand", "--robot-poses", str(rob),
                                      "--target-poses", str(tgt)])
    msg = " ".join(r.output.split())
    assert r.exit_code == 2 and "look like millimetres: pass --units mm" in msg
    r = runner.invoke(calibrate_app, ["hand-eye", "--robot-poses", str(rob), "--target-poses", str(tgt),
                                      "--units", "mm"])  # now the robot's metres read as mm
    assert r.exit_code == 2 and "look like metres" in " ".join(r.output.split())
    r = runner.invoke(calibrate_app, ["hand-eye", "--robot-poses", str(rob), "--target-poses", str(tgt),
                                      "--images", str(tmp_path)])
    assert r.exit_code == 2 and "without images" in r.output


# --- the chain refinement on image points -----------------------------------------------------------
def _detections(s, symmetry=None):
    return {n: Detection(np.arange(len(s.object_points)), uv, s.object_points, symmetry)
            for n, uv in zip(NAMES, s.image_points)}


@pytest.mark.slow
def test_image_chain_refinement_is_the_default_and_beats_the_closed_forms():
    """Pixels with 0.2 px noise, a nearly exact robot (0.02 mm / 0.002°): the default refines
    every closed form on the image and keeps the lowest chain RMS, then the bundle adjustment (its
    noise estimates right: 0.20 px, 0.014 mm, 0.0022°); X within 0.15 mm / 0.02° (measured
    0.11 mm / 0.014°; the plain chain 0.11 mm / 0.009° on this seed — with the robot this exact
    both are near ML) and at least 2x closer than the median closed form (0.25 mm / 0.10°);
    every start reaches the same chain."""
    s = he.synthetic_stations(np.random.default_rng(3), n=20, robot_t_sigma_m=2e-5,
                              robot_r_sigma_rad=np.radians(0.002))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rep = calibrate_hand_eye(_detections(s), dict(zip(NAMES, s.T_base_flange)), "in-hand", K=s.K,
                                 dist=np.zeros(5))
    assert "+refined" in rep.method and set(rep.refined) == set(he.METHODS)
    t, r = _err(rep.result.X, s.X)
    assert t < 0.15 and r < 0.02, (t, r)
    assert rep.bundle is not None and not rep.bundle_note and 0.15 < rep.bundle.px_sigma < 0.25
    closed = [_err(m.solution.X, s.X) for m in rep.methods.values()]
    assert t < 0.5 * np.median([c[0] for c in closed]) and r < 0.5 * np.median([c[1] for c in closed])
    assert np.ptp([f.rms for f in rep.refined.values()]) < 1e-4
    assert 0.2 < rep.fit.rms < 0.4  # ≈ √2 × 0.2 px
    assert set(rep.station_px) == set(NAMES)
    # a closed form by name: no refinement
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rep2 = calibrate_hand_eye(_detections(s), dict(zip(NAMES, s.T_base_flange)), "in-hand", K=s.K,
                                  dist=np.zeros(5), cfg=HandEyeConfig(method="park"))
    assert rep2.method == "park" and rep2.fit is None


@pytest.mark.slow
def test_symmetric_board_flips_are_resolved_from_the_robot():
    """An 8x6 board: every other view detected turned by 180° (image points reversed). The
    pipeline turns them back from the robot's motions and X comes out as with the true labeling."""
    s = he.synthetic_stations(np.random.default_rng(4), grid=(8, 6), n=16, robot_t_sigma_m=2e-5,
                              robot_r_sigma_rad=np.radians(0.002))
    names = NAMES[:16]
    F = np.diag([-1.0, -1.0, 1.0, 1.0])
    F[:2, 3] = [7 * 0.025, 5 * 0.025]  # the turn of this grid (corner (c, r) -> (7 - c, 5 - r))
    assert np.allclose(spatial.apply(F, s.object_points), s.object_points[::-1])
    turned = [i for i in range(16) if i % 2]
    dets = {}
    for i, (n, uv) in enumerate(zip(names, s.image_points)):
        dets[n] = Detection(np.arange(48), uv[::-1].copy() if i in turned else uv, s.object_points, F)
    # the pure function on PnP poses: which views to turn (relative to view 0)
    B = s.T_cam_target.copy()
    B[turned] = B[turned] @ F
    flip = he.resolve_flips(s.T_base_flange, B, F, "in-hand")
    assert [i for i in range(16) if flip[i]] == turned
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rep = calibrate_hand_eye(dets, dict(zip(names, s.T_base_flange)), "in-hand", K=s.K, dist=np.zeros(5))
    assert set(rep.flipped) == {names[i] for i in turned}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        true = calibrate_hand_eye({n: Detection(np.arange(48), uv, s.object_points) for n, uv in
                                   zip(names, s.image_points)}, dict(zip(names, s.T_base_flange)), "in-hand", K=s.K,
                                  dist=np.zeros(5))
    assert _err(rep.result.X, true.result.X)[0] < 1e-3  # as with the true labeling
    t, r = _err(rep.result.X, s.X)
    assert t < 0.2 and r < 0.05, (t, r)  # measured 0.11 mm, 0.030°
    assert ChessboardTarget(cols=7, rows=5).symmetric


# --- the rct real data --------------------------------------------------------------------------------
pytestmark_real = pytest.mark.skipif(ROOT is None, reason="real data not found (set PEGHOLE_REAL_DATA)")


@pytest.fixture(scope="module")
def rct_report():
    imgs, poses, target = io.load_rct(ROOT / "rct_handeye_10x10")
    dets = {n: target.detect(im) for n, im in imgs.items()}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return calibrate_hand_eye(dets, poses, "in-hand", image_size=(640, 480))


@pytestmark_real
def test_rct_every_start_reaches_one_refined_chain(rct_report):
    """#24: the refinement reaches one solution from every closed form (measured: within
    0.001 mm / 0.0001°), while the closed forms spread 14–41 mm apart; the default picks it."""
    rep = rct_report
    X = rep.result.X
    for m, f in rep.refined.items():
        t, r = _err(f.solution.X, X)
        assert t < 0.05 and r < 0.005, m
    spread = [_err(m.solution.X, X)[0] for m in rep.methods.values()]
    assert max(spread) > 10.0
    assert rep.fit.rms < min(np.sqrt((he.chain_reprojection(m.solution.X, m.solution.Y, rep.T_base_flange,
                                                            [rep.detections[n].image_points for n in rep.names],
                                                            [rep.detections[n].object_points for n in rep.names],
                                                            rep.K, rep.dist, "in-hand") ** 2).mean())
                                 for m in rep.methods.values())
    assert rep.fit.rms < 2.5  # measured 1.87 px (upstream accepts < 1.5 px per coordinate: 1.32 here)


@pytestmark_real
def test_rct_pose_pairs_through_the_cli(tmp_path, rct_report):
    """The rct set as pose pairs (robot poses + the per-image PnP poses), no images: the CLI's
    'points' loop residual lands within 5 mm / 0.2° of the image chain (measured 1.7 mm / 0.05°);
    the 'pose' residual, which weighs PnP's poor depth and tilt like the rest, 19 mm / 1.1° away."""
    rep = rct_report
    rob, tgt = tmp_path / "robot.yaml", tmp_path / "target.yaml"
    rob.write_text(yaml.safe_dump([{"name": n, **io.pose_to_dict(T)} for n, T in zip(rep.names, rep.T_base_flange)]))
    tgt.write_text(yaml.safe_dump([{"name": n, "matrix": T.tolist()} for n, T in zip(rep.names, rep.T_cam_target)]))
    res = {}
    for resid in ("points", "pose"):
        out = tmp_path / f"{resid}.json"
        r = runner.invoke(calibrate_app, ["hand-eye", "--robot-poses", str(rob), "--target-poses", str(tgt),
                                          "--loop-residual", resid, "--json", str(out)])
        assert r.exit_code == 0, r.output
        res[resid] = _err(io.pose_from_dict(json.loads(out.read_text())["T_flange_cam"], "X"), rep.result.X)
    assert res["points"][0] < 5.0 and res["points"][1] < 0.2, res
    assert res["pose"][0] < 30.0 and res["pose"][1] < 2.0, res


@pytest.mark.slow
def test_bundle_adjustment_estimates_the_robot_noise():
    """The bundle adjustment with the noise levels from the data (variance components): pixels
    0.15 px and the robot 0.1 mm / 0.01° per axis come back within a factor 1.6 (measured
    0.146 px, 0.087 mm, 0.0095°), and X is closer to the truth than the plain chain's."""
    s = he.synthetic_stations(np.random.default_rng(1000), n=20, px_sigma=0.15, robot_t_sigma_m=1e-4,
                              robot_r_sigma_rad=np.radians(0.01))
    sol = he.solve_hand_eye(s.T_base_flange, s.T_cam_target, "in-hand", "park")
    args = (sol, s.T_base_flange, s.image_points, [s.object_points] * 20, s.K, np.zeros(5))
    ba = he.refine_chain(*args, robot_sigma="auto")
    assert 0.15 / 1.6 < ba.px_sigma < 0.15 * 1.6
    assert 1e-4 / 1.6 < ba.robot_sigma[0] < 1e-4 * 1.6
    assert 0.01 / 1.6 < np.degrees(ba.robot_sigma[1]) < 0.01 * 1.6
    plain = he.refine_chain(*args)
    assert _err(ba.solution.X, s.X)[0] < _err(plain.solution.X, s.X)[0]
