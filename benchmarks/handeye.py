"""Hand–eye benchmark: every closed form against the refinements, on synthetic stations with a
known X and Z and on the real rct data set; simulated sessions and the old rct pitch check on request.

Part ``synthetic`` — per world, mount and seed, 20 stations (``synthetic.synthetic_stations``),
the robot's report off by 0.1 mm / 0.01° per axis in the flange frame, three worlds (``WORLDS``):
``pnp`` (T_cam_target from PnP on a 9x6 grid 25 mm apart seen from 0.35–0.6 m, 0.15 px),
``pnp-far`` (rct-like: 10x10 grid 25.4 mm apart from 0.6–1.0 m, 0.3 px; PnP's depth error 5x its
lateral one) and ``isotropic`` (T_cam_target with isotropic noise 0.2 mm / 0.02°, pose pairs
only). Rows: the seven closed forms (Tsai, Park, Horaud, Andreff, Daniilidis; Shah, Li), the image
default (chain refinement, leave-one-out, bundle adjustment with the noise estimated), the
Cramér–Rao bound at the estimated noise (the BA's Gauss–Newton covariance), the plain chain (robot
taken as exact), the pose-pair default (loop whitened by the modelled covariance) and the isotropic
pose loop. Means over seeds of the errors of X and Z against the truth, with refined / the best
closed form and refined / the median closed form per column.

Part ``real`` — ROS-Industrial's eye-in-hand "test_set_10x10" (15 photos, no reference X: its
README.txt). Upstream's own acceptance (test/extrinsic_hand_eye.cpp: √(ceres cost / residuals) <
1.5 px, camera-to-target vs per-image PnP < 2 cm / 3° mean) at the configured 25.4 mm pitch and at
the 20 mm printed on the label, with the pitch the robot's translations fit; then each method's
distance to the default and the default's leave-one-out spread.

    python benchmarks/handeye.py                                   # synthetic (20 seeds) + real
    python benchmarks/handeye.py --parts synthetic --seeds 20 --workers 2 --json /tmp/he.json
    python benchmarks/handeye.py --parts sessions pitch            # the MuJoCo-rendered sessions

Writes JSON (``--json``) with the commit, CPU, wall time and load average; prints the peak RSS.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import cpu_clock  # noqa: E402

from peghole import spatial  # noqa: E402
from peghole.calibration import handeye as he  # noqa: E402

TARGET_T_MM, TARGET_R_DEG, TARGET_E_MM = 0.3, 0.05, 0.08


def one_trial(args: tuple[str, int]) -> dict:
    """One simulated session; returns plain numbers."""
    mount, seed = args
    from peghole.calibration.sim import SimCalibrationConfig, calibrate_in_sim

    rng = np.random.default_rng(seed)
    frac = float(rng.choice([0.10, 0.15, 0.20]))
    cfg = SimCalibrationConfig(mount=mount, corrupt_fraction=frac)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rep, data, truth = calibrate_in_sim(cfg, rng)
    out = {"mount": mount, "seed": seed, "time_s": time.perf_counter() - t0, "corrupted": sorted(data.corrupted),
           "removed": list(rep.removed), "method": rep.method, "E_mm": rep.E_m * 1e3,
           "t_mm": truth["translation_error_mm"], "r_deg": truth["rotation_error_deg"],
           "p2p_mm": truth.get("point_to_point_error_mm", {}).get("mean", np.nan), "methods": {}}
    for m, r in rep.methods.items():
        t = truth["methods"][m]
        out["methods"][m] = {"t_raw": t["translation_error_mm"], "r_raw": t["rotation_error_deg"],
                             "t_f": t["filtered_translation_error_mm"], "r_f": t["filtered_rotation_error_deg"],
                             "E_raw": r.E_m * 1e3, "E_f": r.E_filtered_m * 1e3,
                             "caught": len(set(r.removed) & set(data.corrupted)),
                             "false": len(set(r.removed) - set(data.corrupted))}
    return out


def stats(x) -> str:
    x = np.asarray(x, float)
    return f"{np.median(x):7.3f} {np.percentile(x, 90):7.3f} {x.max():7.3f}"


def simulation(mounts: list[str], seeds: int, seed0: int, workers: int) -> bool:
    jobs = [(m, seed0 + k) for m in mounts for k in range(seeds)]
    t0 = time.perf_counter()
    if workers > 1:
        with ProcessPoolExecutor(workers) as ex:
            res = list(ex.map(one_trial, jobs))
    else:
        res = [one_trial(j) for j in jobs]
    wall = time.perf_counter() - t0
    ok_all = True
    for mount in mounts:
        rs = [r for r in res if r["mount"] == mount]
        n_bad = sum(len(r["corrupted"]) for r in rs)
        print(f"\n## simulation, {mount}: {len(rs)} seeds x M = 20 poses, {n_bad} corrupted samples in all "
              f"({n_bad / (20 * len(rs)):.0%}); nominal CAD mount is 3.00 mm / 0.300° off")
        print("columns: median / 90th percentile / max over seeds; 'caught' = corrupted samples removed, "
              "'false' = good samples removed (totals)")
        print(f"{'method':<11} {'t raw mm':>23} {'t filt mm':>23} {'r raw deg':>23} {'r filt deg':>23} "
              f"{'E raw mm':>23} {'E filt mm':>23} {'caught':>7} {'false':>6}")
        for m in he.METHODS:
            g = lambda k: [r["methods"][m][k] for r in rs]  # noqa: E731
            print(f"{m:<11} {stats(g('t_raw'))} {stats(g('t_f'))} {stats(g('r_raw'))} {stats(g('r_f'))} "
                  f"{stats(g('E_raw'))} {stats(g('E_f'))} {sum(g('caught')):>4}/{n_bad:<2} {sum(g('false')):>6}")
        t, r, E = [x["t_mm"] for x in rs], [x["r_deg"] for x in rs], [x["E_mm"] for x in rs]
        caught = sum(len(set(x["removed"]) & set(x["corrupted"])) for x in rs)
        false = sum(len(set(x["removed"]) - set(x["corrupted"])) for x in rs)
        print(f"{'auto':<11} {'':>23} {stats(t)} {'':>23} {stats(r)} {'':>23} {stats(E)} {caught:>4}/{n_bad:<2} {false:>6}")
        picks = {}
        for x in rs:
            picks[x["method"]] = picks.get(x["method"], 0) + 1
        print(f"auto picked: {picks}; point-to-point error (5 check views, mean per seed): "
              f"{stats([x['p2p_mm'] for x in rs])} mm")
        meet = [x["t_mm"] <= TARGET_T_MM and x["r_deg"] <= TARGET_R_DEG and x["E_mm"] <= TARGET_E_MM for x in rs]
        print(f"targets (t <= {TARGET_T_MM} mm, r <= {TARGET_R_DEG}°, E <= {TARGET_E_MM} mm, auto with filtering): "
              f"met in {sum(meet)}/{len(rs)} seeds; worst t {max(t):.3f} mm, worst r {max(r):.4f}°, "
              f"worst E {max(E):.3f} mm")
        ok_all &= all(meet)
    print(f"\n({len(jobs)} sessions in {wall:.0f} s wall on {workers} worker(s), "
          f"{np.mean([r['time_s'] for r in res]):.1f} s per session)")
    return ok_all


def _rct_folder() -> Path | None:
    """The rct hand-eye data set ($PEGHOLE_REAL_DATA or ../shared/data/real), None when absent."""
    env = os.environ.get("PEGHOLE_REAL_DATA")
    root = Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
    path = root / "rct_handeye_10x10"
    print(f"\n## real data: {path}")
    if not (path / "cal_data.yaml").is_file():
        print("   not found (set PEGHOLE_REAL_DATA)")
        return None
    return path


def real_data() -> None:
    from peghole import spatial
    from peghole.calibration import io
    from peghole.calibration.pipeline import check_target_scale, hand_eye_at_pitches, pnp_agreement

    path = _rct_folder()
    if path is None:
        return
    imgs, poses, target = io.load_rct(path)
    reps = hand_eye_at_pitches(imgs, poses, target, (0.0254, 0.020), (640, 480))
    rep = reps[0.0254]
    intr = rep.intrinsics
    K = intr.intrinsics
    print(f"{len(rep.names)}/{len(imgs)} photos with the 10x10 grid and its origin dot; intrinsics (k1 k2 k3): "
          f"fx {K.fx:.1f} fy {K.fy:.1f} cx {K.cx:.1f} cy {K.cy:.1f} px, k = {np.round(intr.dist[[0, 1, 4]], 4).tolist()}, "
          f"reprojection RMS {intr.rms_px:.3f} px (worst view {max(intr.view_rms_px.values()):.3f} px; "
          f"upstream accepts < 1.5, aim < 0.5)")
    print(f"{'method':<11} {'E mm @25.4':>11} {'E filt':>8} {'removed':>8} {'PnP mm':>8} {'PnP deg':>8} "
          f"{'E mm @20':>9} {'PnP mm @20':>11}")
    for m in he.METHODS:
        row = []
        for pitch in (0.0254, 0.020):
            r = reps[pitch].methods[m]
            chain = he.chain_target_poses(r.filtered.X, r.filtered.Y, reps[pitch].T_base_flange, "in-hand")
            d = np.array([spatial.pose_error(a, b) for a, b in zip(chain, reps[pitch].T_cam_target)])
            row.append((r, d[:, 0].mean() * 1e3, np.degrees(d[:, 1].mean())))
        (r25, p25, a25), (r20, p20, _) = row
        print(f"{m:<11} {r25.E_m * 1e3:11.2f} {r25.E_filtered_m * 1e3:8.2f} {len(r25.removed):8d} {p25:8.1f} {a25:8.2f} "
              f"{r20.E_m * 1e3:9.2f} {p20:11.1f}")
    t, a, _ = pnp_agreement(rep)
    print(f"chosen ({rep.method}): E {rep.E_m * 1e3:.2f} mm, chain vs per-image PnP {t * 1e3:.1f} mm / "
          f"{np.degrees(a):.2f}° "
          "mean (upstream accepts < 20 mm / 3°, aim < 5 mm / 1°)")
    for pitch in (0.0254, 0.020):
        s = check_target_scale(reps[pitch])
        print(f"start from pitch {pitch * 1e3:.1f} mm: fitted scale {s.scale:.4f} ± {s.scale_std:.4f} -> pitch "
              f"{pitch * s.scale * 1e3:.2f} mm; chain reprojection RMS {s.rms_px:.2f} px (2-D), "
              f"{s.rms_px / np.sqrt(2):.2f} px per coordinate")
    print("pitch: 25.4 mm (the config), not the 20 mm printed on the target — at 20 mm E is "
          f"{reps[0.020].E_m / rep.E_m:.1f}x larger (the loop does not close), and the robot's translations fit "
          "the same ~24.8 mm from either start (-2.3 % of 25.4: a print scaled to fit, or focal length/scale coupling)")


def _err(T, T_true) -> tuple[float, float]:
    t, r = he.mount_error(T, T_true)
    return t * 1e3, float(np.degrees(r))


ROBOT_T_M, ROBOT_R_DEG = 1e-4, 0.01
#: the synthetic worlds: the station geometry and the noise (the robot's report off by 0.1 mm /
#: 0.01° per axis in the flange frame in all)
WORLDS = {
    # T_cam_target from PnP on pixels with 0.15 px noise: 9x6 grid 25 mm apart from 0.35–0.6 m;
    # PnP's error is 0.18 mm in depth vs 0.03 mm laterally, 0.07° in tilt vs 0.02° in roll
    "pnp": dict(px_sigma=0.15),
    # rct-like: a 10x10 grid 25.4 mm apart from 0.6–1.0 m, 0.3 px: depth 0.48 mm vs lateral 0.09 mm
    "pnp-far": dict(px_sigma=0.3, grid=(10, 10), pitch_m=0.0254, distance_m=(0.6, 1.0)),
    # T_cam_target with isotropic Gaussian noise 0.2 mm / 0.02° per axis: pose pairs only
    "isotropic": dict(px_sigma=0.15, target_noise="isotropic", target_t_sigma_m=2e-4,
                      target_r_sigma_rad=np.radians(0.02)),
}
N_STATIONS = 20


def synthetic_trial(args: tuple[str, str, int]) -> dict:
    """One synthetic calibration: X and Z errors (mm, deg) of every closed form and refinement."""
    world, mount, seed = args
    from peghole.calibration.pipeline import calibrate_hand_eye, calibrate_pose_pairs
    from peghole.calibration.targets import Detection

    s = he.synthetic_stations(np.random.default_rng(seed), mount=mount, n=N_STATIONS, robot_t_sigma_m=ROBOT_T_M,
                              robot_r_sigma_rad=np.radians(ROBOT_R_DEG), **WORLDS[world])
    names = [f"s{i:02d}" for i in range(N_STATIONS)]
    out: dict[str, tuple[float, float, float, float]] = {}
    t0 = time.perf_counter()
    for m in he.METHODS:  # the closed forms on the pose pairs
        sol = he.solve_hand_eye(s.T_base_flange, s.T_cam_target, mount, m)
        out[m] = (*_err(sol.X, s.X), *_err(sol.Y, s.Y))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if world != "isotropic":  # image points: the default of `peghole calibrate hand-eye --images`
            dets = {n: Detection(np.arange(len(s.object_points)), uv, s.object_points)
                    for n, uv in zip(names, s.image_points)}
            rep = calibrate_hand_eye(dets, dict(zip(names, s.T_base_flange)), mount, K=s.K, dist=np.zeros(5))
            out["images: default (chain + BA)"] = (*_err(rep.result.X, s.X), *_err(rep.result.Y, s.Y))
            b = rep.bundle.error_bound()  # the Cramér-Rao bound at the estimated noise levels
            out["images: Cramér-Rao bound"] = (b[0] * 1e3, float(np.degrees(b[1])), b[2] * 1e3, float(np.degrees(b[3])))
            plain = rep.refined[min(rep.refined, key=lambda m: rep.refined[m].rms)]
            out["images: chain, robot exact"] = (*_err(plain.solution.X, s.X), *_err(plain.solution.Y, s.Y))
        for w, label in (("model", "pose pairs: default (model)"), ("isotropic", "pose pairs: isotropic loop")):
            pp = calibrate_pose_pairs(s.T_base_flange, s.T_cam_target, names, mount, weighting=w)
            out[label] = (*_err(pp.result.X, s.X), *_err(pp.result.Y, s.Y))
    return {"world": world, "mount": mount, "seed": seed, "errors": out, "time_s": time.perf_counter() - t0}


COLS = ("X_mm", "X_deg", "Z_mm", "Z_deg")


def synthetic(worlds: list[str], mounts: list[str], seeds: int, seed0: int, workers: int) -> dict:
    jobs = [(w, m, seed0 + k) for w in worlds for m in mounts for k in range(seeds)]
    if workers > 1:
        with ProcessPoolExecutor(workers) as ex:
            res = list(ex.map(synthetic_trial, jobs))
    else:
        res = [synthetic_trial(j) for j in jobs]
    summary: dict = {}
    for world in worlds:
        for mount in mounts:
            rs = [r for r in res if r["world"] == world and r["mount"] == mount]
            rows = list(rs[0]["errors"])
            mean = {k: np.mean([r["errors"][k] for r in rs], axis=0) for k in rows}
            closed = np.array([mean[m] for m in he.METHODS])
            best, med = closed.min(axis=0), np.median(closed, axis=0)  # per column over the 7 closed forms
            print(f"\n## synthetic world '{world}', {mount}: mean over {len(rs)} seeds x {N_STATIONS} stations; "
                  f"robot {ROBOT_T_M * 1e3:.1f} mm / {ROBOT_R_DEG}° per axis; {WORLDS[world]}")
            print("errors against the true X and Z; '/best' = refined / the best closed form in that column, "
                  "'/med' = refined / the median closed form")
            print(f"{'method':<32} {'X mm':>7} {'X deg':>7} {'Z mm':>7} {'Z deg':>7}   "
                  f"{'/best X mm, X°, Z mm, Z°':>27}   {'/med X mm, X°, Z mm, Z°':>26}")
            summary.setdefault(world, {})[mount] = {}
            for k in rows:
                e = mean[k]
                ratios = "" if k in he.METHODS else \
                    ("   " + " ".join(f"{x:6.2f}" for x in e / best) + "   " + " ".join(f"{x:6.2f}" for x in e / med))
                print(f"{k:<32} {e[0]:7.3f} {e[1]:7.4f} {e[2]:7.3f} {e[3]:7.4f}{ratios}")
                summary[world][mount][k] = dict(zip(COLS, map(float, e)))
                if k not in he.METHODS:
                    summary[world][mount][k].update({"ratio_best": (e / best).tolist(), "ratio_median": (e / med).tolist()})
            summary[world][mount]["best_closed_form"] = dict(zip(COLS, map(float, best)))
            summary[world][mount]["median_closed_form"] = dict(zip(COLS, map(float, med)))
            for k in rows:
                if "default" in k:
                    r = mean[k] / med
                    print(f"   {k}: halves the median closed form in {int((r <= 0.5).sum())}/4 columns, "
                          f"the best closed form in {int((mean[k] / best <= 0.5).sum())}/4")
    print(f"({len(jobs)} trials, {np.mean([r['time_s'] for r in res]):.1f} s each)")
    return summary


def real_acceptance() -> dict:
    """The rct set against upstream's own acceptance test, and the pitch check (25.4 vs 20 mm)."""
    from peghole.calibration import io
    from peghole.calibration.pipeline import check_target_scale, hand_eye_at_pitches, upstream_acceptance

    path = _rct_folder()
    if path is None:
        return {}
    imgs, poses, target = io.load_rct(path)
    reps = hand_eye_at_pitches(imgs, poses, target, (0.0254, 0.020), (640, 480))
    out: dict = {}
    print("upstream acceptance (industrial_calibration test/extrinsic_hand_eye.cpp, with nominal intrinsics there; "
          "here calibrated from the same photos): sqrt(ceres cost / residuals) < 1.5 px, camera-to-target pose vs "
          "per-image PnP < 20 mm and < 3° mean")
    print(f"{'pitch':>7} {'method':<18} {'2-D px':>7} {'px/coord':>8} {'upstream':>8} {'PnP mm':>7} {'PnP °':>6} "
          f"{'E mm':>6} {'scale':>14} {'BA robot σ':>16} {'passes':>6}")
    for pitch, rep in reps.items():
        acc = upstream_acceptance(rep)
        sc = check_target_scale(rep)
        b = rep.bundle
        ba = "" if b is None else f"{b.robot_sigma[0] * 1e3:.1f} mm/{np.degrees(b.robot_sigma[1]):.2f}°" + \
            (" kept" if not rep.bundle_note else " no")
        print(f"{pitch * 1e3:5.1f}mm {rep.method:<18} {acc['chain_rms_px_2d']:7.3f} {acc['chain_rms_px_per_coordinate']:8.3f} "
              f"{acc['upstream_rms_px']:8.3f} {acc['pnp_position_mm']:7.1f} {acc['pnp_orientation_deg']:6.2f} "
              f"{rep.E_m * 1e3:6.2f} {sc.scale:7.4f}±{sc.scale_std:.4f} {ba:>16} {str(acc['passes']):>6}")
        out[f"{pitch * 1e3:.1f}mm"] = {**acc, "method": rep.method, "E_mm": rep.E_m * 1e3, "scale": sc.scale,
                                      "scale_std": sc.scale_std, "fitted_pitch_mm": pitch * sc.scale * 1e3,
                                      "bundle_kept": b is not None and not rep.bundle_note,
                                      "removed": list(rep.removed)}
    p25, p20 = out["25.4mm"], out["20.0mm"]
    print(f"pitch: the robot's translations fit {p25['fitted_pitch_mm']:.2f} mm from the 25.4 mm start and "
          f"{p20['fitted_pitch_mm']:.2f} mm from the 20 mm start; at 20 mm the chain misses per-image PnP by "
          f"{p20['pnp_position_mm']:.0f} mm (vs {p25['pnp_position_mm']:.0f} mm) and E is "
          f"{p20['E_mm'] / p25['E_mm']:.1f}x larger: the pitch is 25.4 mm (cal_data.yaml), not the 20 mm on the label")
    return out


def real_reference() -> dict:
    """The rct set: every closed form and refinement against the default's refined chain."""
    from peghole.calibration import io
    from peghole.calibration.pipeline import HandEyeConfig, calibrate_hand_eye, calibrate_pose_pairs, pnp_agreement

    path = _rct_folder()
    if path is None:
        return {}
    imgs, poses, target = io.load_rct(path)
    dets = {n: target.detect(im) for n, im in imgs.items()}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rep = calibrate_hand_eye(dets, poses, "in-hand", image_size=(640, 480))
    X0, Z0 = rep.result.X, rep.result.Y
    uvs = [rep.detections[n].image_points for n in rep.names]
    objs = [rep.detections[n].object_points for n in rep.names]
    t_pnp, r_pnp, _ = pnp_agreement(rep)
    print(f"default ({rep.method}): chain RMS {rep.fit.rms:.2f} px (2-D; {rep.fit.rms / np.sqrt(2):.2f} px per "
          f"coordinate, upstream accepts < 1.5), chain vs PnP {t_pnp * 1e3:.1f} mm / {np.degrees(r_pnp):.2f}° mean "
          f"(upstream < 20 mm / 3°), removed: {list(rep.removed) or 'none'}")
    # the default's own leave-one-out spread
    loo = []
    for i in range(len(rep.names)):
        keep = [k for k in range(len(rep.names)) if k != i]
        f = he.refine_chain(rep.fit.solution, rep.T_base_flange[keep], [uvs[k] for k in keep], [objs[k] for k in keep],
                            rep.K, rep.dist)
        loo.append(_err(f.solution.X, X0))
    loo = np.array(loo)
    print(f"leave-one-out spread of the default's X: max {loo[:, 0].max():.2f} mm / {loo[:, 1].max():.3f}°, "
          f"median {np.median(loo[:, 0]):.2f} mm / {np.median(loo[:, 1]):.3f}°")
    rows = {}
    print(f"{'method (distance to the default)':<34} {'X mm':>8} {'X deg':>8} {'Z mm':>8} {'Z deg':>8} {'chain px':>9}")
    for m, r in rep.methods.items():
        px = he.chain_reprojection(r.solution.X, r.solution.Y, rep.T_base_flange, uvs, objs, rep.K, rep.dist, "in-hand")
        rows[m] = (*_err(r.solution.X, X0), *_err(r.solution.Y, Z0), float(np.sqrt((px ** 2).mean())))
        f = rep.refined[m]
        rows[f"{m} + refined"] = (*_err(f.solution.X, X0), *_err(f.solution.Y, Z0), f.rms)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for label, cfg in (("auto + intrinsics", HandEyeConfig(refine_intrinsics=True)),
                           ("auto + robot BA 0.1 mm/0.01°", HandEyeConfig(robot_sigma_mm=0.1, robot_sigma_deg=0.01)),
                           ("auto + robot BA 1 mm/0.1°", HandEyeConfig(robot_sigma_mm=1.0, robot_sigma_deg=0.1)),
                           ("refined + BA σ estimated", HandEyeConfig(method="refined", robot_sigma_auto=True))):
            r2 = calibrate_hand_eye(dets, poses, "in-hand", image_size=(640, 480), cfg=cfg)
            rows[label] = (*_err(r2.result.X, X0), *_err(r2.result.Y, Z0), r2.fit.rms)
            if cfg.robot_sigma_auto:
                print(f"variance components on rct: pixels {r2.fit.px_sigma:.3f} px, robot "
                      f"{r2.fit.robot_sigma[0] * 1e3:.2f} mm / {np.degrees(r2.fit.robot_sigma[1]):.3f}° — far beyond "
                      "a robot's noise: a systematic error (target scale, intrinsics, kinematics) the chain cannot "
                      "take up, so the bundle adjustment lets the stations float")
        for resid in ("pose", "points"):
            pp = calibrate_pose_pairs(rep.T_base_flange, rep.T_cam_target, rep.names, "in-hand", residual=resid)
            px = he.chain_reprojection(pp.result.X, pp.result.Y, rep.T_base_flange, uvs, objs, rep.K, rep.dist,
                                       "in-hand")
            rows[f"pose pairs: {resid}"] = (*_err(pp.result.X, X0), *_err(pp.result.Y, Z0),
                                            float(np.sqrt((px ** 2).mean())))
    for k, v in rows.items():
        print(f"{k:<34} {v[0]:8.2f} {v[1]:8.3f} {v[2]:8.2f} {v[3]:8.3f} {v[4]:9.3f}")
    # the guess of cal_data.yaml: camera_mount_to_camera (0, 0, 0), qz = -0.707107
    guess = spatial.transform_from(Rotation.from_quat([0, 0, -0.707107, 0.707107]).as_matrix(), [0, 0, 0])
    gt, gr = _err(guess, X0)
    print(f"(the data set's initial guess for X, not a reference, is {gt:.1f} mm / {gr:.2f}° from the default)")
    return {"default_method": rep.method, "chain_rms_px": rep.fit.rms, "pnp_agreement_mm": t_pnp * 1e3,
            "pnp_agreement_deg": float(np.degrees(r_pnp)), "loo_max_mm": float(loo[:, 0].max()),
            "loo_max_deg": float(loo[:, 1].max()),
            "methods": {k: dict(zip(("X_mm", "X_deg", "Z_mm", "Z_deg", "chain_px"), map(float, v)))
                        for k, v in rows.items()}}


def main() -> None:
    import json
    import resource

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--parts", nargs="+", default=["synthetic", "real"],
                    choices=["synthetic", "real", "sessions", "pitch"])
    ap.add_argument("--seeds", type=int, default=20, help="synthetic trials (and sessions) per mount and world")
    ap.add_argument("--worlds", nargs="+", default=list(WORLDS), choices=list(WORLDS))
    ap.add_argument("--seed0", type=int, default=1000)
    ap.add_argument("--mounts", nargs="+", default=["in-hand", "to-hand"], choices=["in-hand", "to-hand"])
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None, help="write the figures and the machine as JSON")
    a = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    load0, t0 = os.getloadavg(), time.perf_counter()
    doc: dict = {"machine": cpu_clock.machine(), "noise": {"robot_t_mm": ROBOT_T_M * 1e3, "robot_r_deg": ROBOT_R_DEG,
                                                  "worlds": {k: {a: (list(v) if isinstance(v, tuple) else v)
                                                                 for a, v in w.items()} for k, w in WORLDS.items()}}}
    if "synthetic" in a.parts:
        doc["synthetic"] = synthetic(a.worlds, a.mounts, a.seeds, a.seed0, a.workers)
    if "real" in a.parts:
        doc["real_acceptance"] = real_acceptance()
        doc["real"] = real_reference()
    if "sessions" in a.parts:
        ok = simulation(a.mounts, a.seeds, a.seed0, a.workers)
        print("\nall simulation targets met" if ok else "\nsome simulation targets missed (see above)")
    if "pitch" in a.parts:
        real_data()
    wall = time.perf_counter() - t0
    rss_mb = max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                 resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss) / 1024.0
    doc.update({"wall_s": wall, "load_average_start": list(load0), "load_average_end": list(os.getloadavg()),
                "peak_rss_mb": rss_mb})
    print(f"\nwall {wall:.0f} s, load average {load0[0]:.2f} at start / {os.getloadavg()[0]:.2f} at end, "
          f"peak RSS {rss_mb:.0f} MB, commit {doc['machine']['commit'][:10]}, CPU {doc['machine']['cpu']}")
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(doc, indent=2, default=float))
        print(f"wrote {a.json}")


if __name__ == "__main__":
    import cpu_clock  # CPU time beside wall time, printed at exit

    cpu_clock.report_at_exit()
    main()
