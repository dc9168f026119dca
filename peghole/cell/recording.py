"""A Rerun recording (``.rrd``) of one cell's run, for ``peghole run --cell X --rerun`` and
``peghole view RUN_DIR``.

What each cell records (entity paths under ``world/`` are 3D, base frame, metres; time is the
``sim_time`` timeline, seconds of robot time):

- arm: the part's CAD mesh at the estimated and at the true pose, the reconstruction, each scan
  view as a camera (believed pose, ``rr.Pinhole``) with its depth image, the estimated and true
  holes, the robot's links over the whole run (MuJoCo forward kinematics of the joint angles that
  ``tracking`` took from every workcell step; without it, of those the insertions recorded), and
  per insertion the true tip path (the search) and the forces over time;
- insert: the same for its one insertion (the part at its true pose, the estimated hole);
- gantry: the top camera's raw and undistorted images, each found template's outline, centre
  and angle and the truth (``cell.overlays``);
- plug: the depth camera (true pose, pinhole, depth image) with the segmentation mask and the
  truth, B's CAD at the estimated and the true pose, the distractors;
- localize: the part at both poses, the views and the estimated holes.

rerun-sdk is imported only here (``require_rerun`` says how to install it). ``strict`` makes a
bad log call raise instead of warning (the tests).
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np

from peghole.errors import ConfigError

FPS = 30.0  # robot links and forces are logged at this rate (the traces are at 1 kHz)
PART_TRUE = (120, 180, 255, 160)
PART_EST = (255, 160, 40, 160)


def require_rerun() -> None:
    """Refuses with how to install it when rerun-sdk is missing."""
    try:
        import rerun  # noqa: F401
    except ImportError as e:
        raise ConfigError("--rerun needs rerun-sdk: pip install -e '.[viz]' (rerun-sdk==0.41.0); then "
                          "`peghole view RUN_DIR` opens the recording") from e


class JointTrack:
    """A ``Workcell`` step hook: the arm's joint angles at ``fps`` of robot time, over the whole run
    (scan moves, picks and insertions alike); ``t`` (s) and ``q`` (7,) rad per sample."""

    def __init__(self, fps: float = FPS) -> None:
        self.dt, self.t, self.q = 1.0 / fps, [], []
        self._t0 = None

    def __call__(self, cell) -> None:
        t = float(cell.data.time)
        if self._t0 is None or (self.t and t < self.t[-1]):  # the first step, or a clock that started again
            self._t0 = t - len(self.t) * self.dt
        if t + 1e-9 >= self._t0 + len(self.t) * self.dt:  # on the fps grid of robot time
            self.t.append(t)
            self.q.append(cell.data.qpos[:7].copy())


@contextlib.contextmanager
def tracking(active: bool = True):
    """Record the joint angles of every workcell step inside the block (``JointTrack``); None when
    not ``active``."""
    if not active:
        yield None
        return
    from peghole.sim.workcell import Workcell

    track = JointTrack()
    Workcell.step_hooks.append(track)
    try:
        yield track
    finally:
        Workcell.step_hooks.remove(track)


def write_recording(cell: str, result, config, path: str | Path, strict: bool = False,
                    track: JointTrack | None = None) -> Path:
    """Write ``cell``'s recording of ``result`` (run with ``config``) to ``path``; returns it.
    ``track``: the run's joint angles (``tracking``), drawn as the robot's links over time."""
    require_rerun()
    import rerun as rr

    writers = {"arm": _arm, "insert": _insert, "gantry": _gantry, "plug": _plug, "localize": _localize}
    if cell not in writers:
        raise ConfigError(f"no recording for the {cell} cell (cells with one: {', '.join(writers)})")
    path = Path(path)
    rr.set_strict_mode(strict)
    rec = rr.RecordingStream(f"peghole-{cell}")
    rec.save(str(path))
    try:
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        links = writers[cell](rec, result, config)  # the robot's link meshes where the cell has a robot
        if links is not None:
            t, q = (track.t, track.q) if track is not None and track.t else _recorded_joints(result)
            for ti, qi in zip(t, q):
                rec.set_time("sim_time", duration=float(ti))
                links.log_pose(rec, "world/robot", qi)
    finally:
        rec.flush()
        rec.disconnect()
    return path


# --------------------------------------------------------------------------- building blocks


def _mesh(rec, entity: str, mesh, T: np.ndarray, color) -> None:
    """A trimesh at the pose ``T`` (4x4, base frame)."""
    import rerun as rr

    rec.log(entity, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]), static=True)
    rec.log(entity, rr.Mesh3D(vertex_positions=np.asarray(mesh.vertices, np.float32),
                              triangle_indices=np.asarray(mesh.faces, np.uint32),
                              vertex_normals=np.asarray(mesh.vertex_normals, np.float32), albedo_factor=color),
            static=True)


def _hole(rec, entity: str, center, axis, color, length: float = 0.03) -> None:
    import rerun as rr

    rec.log(entity, rr.Arrows3D(origins=[center], vectors=[length * np.asarray(axis)], colors=[color], radii=0.0008),
            static=True)


def _camera(rec, entity: str, T_base_cam: np.ndarray, K, depth: np.ndarray | None, static: bool = True) -> None:
    """A camera frustum (pinhole, OpenCV axes: x right, y down, z forward) with its depth image."""
    import rerun as rr

    rec.log(entity, rr.Transform3D(translation=T_base_cam[:3, 3], mat3x3=T_base_cam[:3, :3]), static=static)
    rec.log(entity, rr.Pinhole(image_from_camera=np.asarray(K.K, float), resolution=[K.width, K.height],
                               camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.05), static=static)
    if depth is not None:
        d = np.nan_to_num(np.asarray(depth, np.float32), nan=0.0)
        rec.log(f"{entity}/depth", rr.DepthImage(d, meter=1.0), static=static)


class _Links:
    """The robot's link meshes of a MuJoCo model (visual geoms of the arm and hand) and their poses
    for given joint angles (``mj_kinematics``)."""

    def __init__(self, model) -> None:
        import mujoco

        self.mj, self.model, self.data = mujoco, model, mujoco.MjData(model)
        names = [model.body(b).name for b in range(model.nbody)]
        robot_bodies = {b for b, n in enumerate(names) if n.startswith(("fr3_", "link", "hand", "finger", "left", "right"))
                        or "finger" in n or "hand" in n}
        self.geoms = [g for g in range(model.ngeom) if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH
                      and model.geom_bodyid[g] in robot_bodies and model.geom_contype[g] == 0
                      and model.geom_conaffinity[g] == 0]

    def log_meshes(self, rec, root: str) -> None:
        import rerun as rr

        m = self.model
        for g in self.geoms:
            k = m.geom_dataid[g]
            v0, nv, f0, nf = m.mesh_vertadr[k], m.mesh_vertnum[k], m.mesh_faceadr[k], m.mesh_facenum[k]
            rgba = (np.clip(m.geom_rgba[g], 0, 1) * 255).astype(np.uint8)
            rec.log(f"{root}/geom_{g}/mesh", rr.Mesh3D(vertex_positions=m.mesh_vert[v0:v0 + nv].astype(np.float32),
                                                        triangle_indices=m.mesh_face[f0:f0 + nf].astype(np.uint32),
                                                        albedo_factor=rgba if rgba[3] else (200, 200, 200, 255)),
                    static=True)

    def log_pose(self, rec, root: str, q: np.ndarray) -> None:
        import rerun as rr

        self.data.qpos[:7] = q
        self.mj.mj_kinematics(self.model, self.data)
        for g in self.geoms:
            rec.log(f"{root}/geom_{g}", rr.Transform3D(translation=self.data.geom_xpos[g],
                                                      mat3x3=self.data.geom_xmat[g].reshape(3, 3)))


def _recorded_joints(result) -> tuple[list, list]:
    """Without a joint track: the joint angles the insertions recorded (traces ``q``), at FPS."""
    traces = [h.traces for h in result.holes] if hasattr(result, "holes") else [getattr(result, "traces", {})]
    t, q = [], []
    for tr in traces:
        if tr and len(tr.get("t", ())) and len(tr.get("q", ())):
            idx = np.unique(np.searchsorted(tr["t"], np.arange(tr["t"][0], tr["t"][-1], 1.0 / FPS)))
            t += list(tr["t"][idx])
            q += list(tr["q"][idx])
    return t, q


def _insertion(rec, root: str, traces: dict, timeline: list[dict]) -> None:
    """One insertion over time: the true tip path (search), the holes, the forces."""
    import rerun as rr

    t = np.asarray(traces["t"])
    if not len(t):
        return
    T_bh = np.asarray(traces["T_base_hole"])
    tip = traces["tip_hole"] @ T_bh[:3, :3].T + T_bh[:3, 3]  # the true tip, base frame
    rec.log(f"world/{root}/tip_path", rr.LineStrips3D([tip.astype(np.float32)], radii=0.0003, colors=[(255, 60, 60)]),
            static=True)
    _hole(rec, f"world/{root}/hole_true", T_bh[:3, 3], T_bh[:3, 2], (60, 200, 255))
    _hole(rec, f"world/{root}/hole_estimated", traces["estimate_center"], traces["estimate_axis"], (255, 160, 40))
    idx = np.unique(np.searchsorted(t, np.arange(t[0], t[-1], 1.0 / FPS)))
    series = {"true_abs": ("true |f|", traces["f_true"]), "estimated_abs": ("estimated |f|", traces["f_est_abs"]),
              "estimated_along_n": ("estimated f along n", traces["f_est_n"])}
    for k, axis in enumerate("xyz"):
        series[f"estimated_F{axis}"] = (f"estimated F{axis} (base)", traces["f_est_xyz"][:, k])
        series[f"true_F{axis}"] = (f"true F{axis} (base)", traces["f_true_xyz"][:, k])
    for name, (label, _) in series.items():
        rec.log(f"forces/{root}/{name}", rr.SeriesLines(names=label), static=True)
    series = {name: v for name, (_, v) in series.items()}
    for i in idx:
        rec.set_time("sim_time", duration=float(t[i]))
        for name, v in series.items():
            if np.isfinite(v[i]):
                rec.log(f"forces/{root}/{name}", rr.Scalars(float(v[i])))
        rec.log(f"world/{root}/tip", rr.Points3D([tip[i]], radii=0.0015, colors=[(255, 60, 60)]))
    for p in timeline:
        if np.isfinite(p["t_start_s"]):
            rec.set_time("sim_time", duration=float(p["t_start_s"]))
            rec.log(f"phases/{root}", rr.TextLog(p["phase"]))


# --------------------------------------------------------------------------- the cells


def _arm(rec, result, job) -> _Links | None:
    import rerun as rr

    if result.T_base_part_true is not None:  # the simulated cell's truth (a real one has none)
        _mesh(rec, "world/part_true", result.part_true.mesh, result.T_base_part_true, PART_TRUE)
    if result.T_base_part_estimated is not None:
        _mesh(rec, "world/part_estimated", result.workpiece.mesh, result.T_base_part_estimated, PART_EST)
    loc = result.localization
    if loc is not None:
        rec.log("world/reconstruction", rr.Points3D(np.asarray(loc.reconstruction.cloud.points, np.float32),
                                                    radii=0.0007), static=True)
    for k, v in enumerate(result.views):
        _camera(rec, f"world/scan_views/{k}", v.T_base_cam, v.K, v.depth)
    from peghole.sim.workcell import Workcell

    cell = Workcell(result.part_true, result.holes[0].name, job.workcell, np.random.default_rng(0),
                    T_base_part=result.T_base_part_true)  # the arm's meshes (the grasp does not matter here)
    links = _Links(cell.model)
    links.log_meshes(rec, "world/robot")
    for h in result.holes:
        if h.center_m is not None:
            _hole(rec, f"world/holes/{h.name}/estimated", h.center_m, h.axis, PART_EST[:3])
        if h.traces:
            _insertion(rec, f"insertions/{h.name}", h.traces, h.timeline)
    return links


def _insert(rec, result, job) -> _Links:
    from peghole.cad import load_workpiece
    from peghole.cell.insert_job import _rng_streams
    from peghole.sim.workcell import Workcell

    tr = result.traces
    if not tr:
        raise ConfigError("the insert cell's recording needs the traces: run it with record=True")
    workpiece = load_workpiece(job.workpiece)
    rng_cell, _ = _rng_streams(job.seed)
    cell = Workcell(workpiece, result.hole, job.workcell, rng_cell)  # the run's cell again (same seed)
    _mesh(rec, "world/part_true", workpiece.mesh, cell.T_base_part, PART_TRUE)
    _insertion(rec, "insertion", tr, result.timeline)
    links = _Links(cell.model)
    links.log_meshes(rec, "world/robot")
    return links


def _gantry(rec, rep: dict, cfg) -> None:
    import rerun as rr

    from peghole.cell.overlays import gantry_outlines, gantry_views

    views = gantry_views(cfg, rep)
    rec.log("top/raw", rr.Image(views.top), static=True)
    rec.log("top/undistorted", rr.Image(views.undistorted), static=True)
    for it in gantry_outlines(cfg, rep, views):
        t = it["truth"]
        rec.log(f"top/undistorted/truth/{it['name']}", rr.LineStrips2D([np.vstack([t["outline_px"], t["outline_px"][:1]]),
                                                                        t["tick_px"]], colors=[(255, 255, 255)]),
                static=True)
        if it["found"]:
            e = it["estimate"]
            color = (60, 255, 60) if it["inserted"] else (255, 160, 40)
            rec.log(f"top/undistorted/found/{it['name']}",
                    rr.LineStrips2D([np.vstack([e["outline_px"], e["outline_px"][:1]]), e["tick_px"]], colors=[color]),
                    static=True)
            rec.log(f"top/undistorted/found/{it['name']}/centre",
                    rr.Points2D([e["centre_px"]], colors=[color], radii=2.0,
                                labels=[f"{it['name']} {it['angle_deg']:.1f}° {it['error_mm']:.2f} mm"]), static=True)
        else:
            rec.log(f"top/undistorted/not_found/{it['name']}",
                    rr.Points2D([t["centre_px"]], colors=[(255, 40, 40)], radii=3.0, labels=[f"{it['name']}: not found"]),
                    static=True)


def _plug(rec, rep: dict, job) -> None:
    import rerun as rr

    from peghole.cad.plugs import plug_b
    from peghole.cell.overlays import plug_views

    v = plug_views(job, rep)
    _camera(rec, "world/camera", v.T_base_cam, v.K, v.depth)
    label = np.where(v.mask & (v.label > 0), 1, np.where(v.mask, 2, np.where(v.label > 0, 3, 0))).astype(np.uint8)
    rec.log("world/camera", rr.AnnotationContext([(1, "B found", (40, 220, 40)), (2, "called B, is not", (255, 40, 40)),
                                                  (3, "B missed", (40, 90, 255))]), static=True)
    rec.log("world/camera/segmentation", rr.SegmentationImage(label), static=True)
    T_est = v.T_base_cam @ v.T_cam_part_estimated  # the estimate in the camera frame, put where the camera is
    _mesh(rec, "world/part_true", plug_b().mesh, v.scene.T_base_part, PART_TRUE)
    _mesh(rec, "world/part_estimated", plug_b().mesh, T_est, PART_EST)
    for name, mesh, T in v.scene.objects[1:]:
        _mesh(rec, f"world/distractors/{name}", mesh, T, (150, 150, 150, 255))


def _localize(rec, run, job) -> None:
    import rerun as rr

    report = run.report
    _mesh(rec, "world/part_true", run.workpiece.mesh, np.array(report["T_base_part_true"]), PART_TRUE)
    if report.get("T_base_part_estimated") is not None:
        _mesh(rec, "world/part_estimated", run.workpiece.mesh, np.array(report["T_base_part_estimated"]), PART_EST)
    for k, v in enumerate(getattr(run.scan, "views", []) or []):
        _camera(rec, f"world/scan_views/{k}", v.T_base_cam, v.K, v.depth)
    for h in report["holes"]:
        _hole(rec, f"world/holes/{h['name']}/estimated", h["estimate_m"], h["axis_estimate"], PART_EST[:3])
        rec.log(f"world/holes/{h['name']}/true", rr.Points3D([h["truth_m"]], radii=0.001, colors=[PART_TRUE[:3]]),
                static=True)
