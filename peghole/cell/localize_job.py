"""`peghole localize`: a simulated scan of a randomly placed part, localized and scored."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from peghole.cad import load_workpiece
from peghole.config import LocalizeJob, write_config
from peghole.perception.pipeline import localize
from peghole.sim.evaluate import score


@dataclass
class LocalizeRun:
    """One localize trial: the JSON-ready ``report`` and what its run folder draws from."""

    report: dict
    job: LocalizeJob
    workpiece: object
    scan: object
    result: object


def run_localize(job: LocalizeJob, progress: Callable[[str], None] | None = None, save: Path | None = None) -> dict:
    """Run the job; returns the report (JSON-ready). ``save`` writes clouds, config and result."""
    run = localize_trial(job, progress)
    if save is not None:
        save_localization(run, save)
    return run.report


def localize_trial(job: LocalizeJob, progress: Callable[[str], None] | None = None,
                   derive_from_part: bool = True, keep_prior: bool = False) -> LocalizeRun:
    """Scan the part placed by ``job.seed``, localize its holes, score them against the truth.
    ``derive_from_part``: the scan and perception settings still at their defaults are derived
    from the part (peghole.perception.part_settings; the report's config is the effective one);
    False runs the defaults as they are (the benchmarks' baseline). ``keep_prior``: a part dropped
    anywhere keeps the job's ``placement_prior`` (a baseline that takes the nominal pose as a prior
    anyway: benchmarks/perception.py); otherwise it gets none."""
    say = progress or (lambda s: None)
    from peghole.cad.resting import face_of, on_face

    workpiece = on_face(load_workpiece(job.scene.workpiece), job.scene.resting_face)
    if job.scene.placement == "anywhere" and not keep_prior:  # a part dropped anywhere leaves no pose prior to use
        job.perception.localize.placement_prior = "none"
    if job.perception.localize.rest_faces == "auto":  # nor a face, when it may lie on any: every stable one is tried
        job.perception.localize.rest_faces = "any_stable" if job.scene.faces == "any_stable" else "nominal"
    own_scan, own_perception = job.scan, job.perception  # the close look derives its own from these
    if derive_from_part:
        from peghole.perception.part_settings import derive

        job = job.model_copy()
        job.scan, job.perception, _ = derive(workpiece, job.camera, job.scene, job.scan, job.perception)
    # Keep the pipeline's plausibility bounds in step with the scene's placement range.
    job.perception.localize.max_offset_m = max(job.perception.localize.max_offset_m, job.scene.max_offset_m)
    job.perception.localize.max_tilt_deg = max(job.perception.localize.max_tilt_deg, job.scene.max_yaw_deg)
    from peghole.sim.scan import simulate_scan

    say("scan")
    t0 = time.perf_counter()
    scan = simulate_scan(workpiece, job.scene, job.camera, job.scan, np.random.default_rng(job.seed),
                         pose_errors=job.camera_pose, world=job.world)
    t_scan = time.perf_counter() - t0
    result = localize(scan.views, workpiece, scan.T_base_part_nominal, job.scene.table_z_m, job.perception,
                      job.seed, progress=say)
    nbv = None
    if result.registration.ambiguous and result.registration.competitors and job.next_best_view.enabled:
        result, nbv = next_best_view(job, workpiece, scan, result, say)  # rival poses: one more view decides
    close = {"taken": False, "reason": "placed at its nominal pose"}
    if job.scene.placement == "anywhere" and derive_from_part:  # found on the wide scan: measured on a close one
        from peghole.perception.close_look import close_settings, look_closer

        part, *near = close_settings(result, workpiece, job.camera, job.scene, own_scan, own_perception)
        g = np.random.default_rng([job.seed, 1])  # the close look's own draws: the wide scan's stay as they were
        result, close = look_closer(result, part, lambda T: scan.capture(T, g)[0], *near, job.scan.distance_m,
                                    job.seed, say)
    scores = score(result, scan, workpiece)
    notes = {h.name: h.note for h in result.holes}
    report = {
        "workpiece": workpiece.name,
        "seed": job.seed,
        "holes": [asdict(s) | {"note": notes[s.name]} for s in scores],
        "registration": {"fitness": result.registration.fitness, "rmse_mm": result.registration.rmse * 1e3,
                         "candidates": result.registration.attempts, "winner": result.registration.method,
                         "pose_found": result.registration.pose_found, "ambiguous": result.registration.ambiguous,
                         "margin": result.registration.margin, "face": result.registration.face,
                         "competitors": result.registration.competitors},
        "face_true": face_of(workpiece, scan.T_base_part_true),
        "views_used": result.used_views,
        "next_best_view": nbv,
        "close_look": close,
        "timings_s": result.timings_s | {"simulated_scan": t_scan},
        "T_base_part_estimated": result.T_base_part.tolist(),
        "T_base_part_true": scan.T_base_part_true.tolist(),
        "config": job.model_dump(mode="json"),
    }
    return LocalizeRun(report, job, workpiece, scan, result)


def next_best_view(job: LocalizeJob, workpiece, scan, result, say: Callable[[str], None]) -> tuple[object, dict]:
    """(localization, record) after one more view of an ambiguous pose: a free camera (every
    candidate is reachable, unlike the arm's), the same scene and camera errors as the scan, its
    own draws (the wide scan's and the close look's stay as they were)."""
    from peghole.perception.next_best_view import look_again, view_terms
    from peghole.perception.pipeline import look_elsewhere

    nb = job.next_best_view
    g = np.random.default_rng([job.seed, 2])
    distance, noise = view_terms(nb, job.camera, workpiece, job.scan.distance_m)
    return look_again(result, workpiece, nb, scan.views[0].K, job.scene.table_z_m, distance,
                      job.perception.localize.distinct_hole_m, job.perception, lambda Ts: [(T, None) for T in Ts],
                      lambda T, _: scan.capture([T], g)[0][0], noise, lambda s: say(f"localize: {s}"),
                      lambda loc: look_elsewhere(loc, workpiece, job.perception, scan.T_base_part_nominal, job.seed))


def save_localization(run: LocalizeRun, save: Path) -> list[Path]:
    """The run folder: effective config, result.json, the reconstruction and the CAD at the
    estimated pose, every view at its refined pose (every 4th point), as PLY."""
    import open3d as o3d

    from peghole import spatial
    from peghole.perception.localize import cached_model_cloud
    from peghole.sensors.camera import points_from_depth

    job, result, scan, workpiece = run.job, run.result, run.scan, run.workpiece
    save.mkdir(parents=True, exist_ok=True)
    out = [write_config(job, save / "config.yaml")]
    o3d.io.write_point_cloud(str(save / "reconstruction.ply"), result.reconstruction.cloud)
    model = o3d.geometry.PointCloud(cached_model_cloud(workpiece, job.perception.localize.model_spacing_m))
    o3d.io.write_point_cloud(str(save / "cad_at_estimated_pose.ply"), model.transform(result.T_base_part))
    out += [save / "reconstruction.ply", save / "cad_at_estimated_pose.ply"]
    close = run.report.get("close_look", {}).get("taken", False)  # the views measured on: the close look's then
    views = result.views if close else [scan.views[k] for k in result.used_views]
    for k, v, T in zip(result.used_views, views, result.reconstruction.T_base_cam):  # every 4th point, refined pose
        pts = spatial.apply(T, points_from_depth(v.depth, v.K)[0][::4])
        o3d.io.write_point_cloud(str(save / f"view_{k:02d}.ply"), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)))
        out.append(save / f"view_{k:02d}.ply")
    (save / "result.json").write_text(json.dumps(run.report, indent=2))
    return out + [save / "result.json"]
