"""The gantry cell of seed 001 in MuJoCo: a Cartesian robot over a table with pegs and holes.

World frame: the table top is z = 0, x and y along the gantry's X and Y axes, home at the table
corner. The gantry is three slide joints (X, Y and Z, Z measured *down* from the home height)
with stiff position actuators, a hinge for the gripper roll and two slide fingers that close
along the roll frame's y axis. Pegs are free bodies (convex prisms with a 45° tip chamfer:
round = 32-gon, square, hexagon; the keyed peg is round plus a key box along its +x); each hole
is a module of boxes — a ring whose inner faces are the hole's polygon at the peg's size plus
half the clearance, a square plate patch around it — on the table (``sim/modules.py``'s
construction, generalised to 4- and 6-sided bores and a key slot). Contact settings follow
DESIGN.md (1 ms, Newton, ccd_tolerance 1e-10, stiff solref/solimp, margin = gap = 0).

``GantrySim.execute`` runs the driver's commands: a pulse train becomes an axis set-point
N·T/R, ramped at the pulse-rate speed and held until the axis settles; a servo position becomes
a roll or finger set-point.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from peghole.errors import ConfigError, RobotError
from peghole.robots.gantry import AXES, Command, GantryKinematicsConfig, finger_opening_m, pulses_to_m, servo_to_angle
from peghole.sim.modules import ContactMaterial

Shape = Literal["round", "square", "hex", "keyed"]
SHAPES: tuple[Shape, ...] = ("round", "square", "hex", "keyed")
#: rotational symmetry of each shape (0: round, any angle)
SYMMETRY = {"round": 0, "square": 4, "hex": 6, "keyed": 1}
_SIDES = {"round": 32, "square": 4, "hex": 6, "keyed": 32}
_PHASE = {"round": np.pi / 32, "square": np.pi / 4, "hex": 0.0, "keyed": np.pi / 32}  # vertex angle offset

WORK_BIT, PEG_BIT, FINGER_BIT = 1, 2, 4


class GantrySceneConfig(BaseModel):
    """Geometry of the cell (metres) and randomisation ranges."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    shapes: tuple[Shape, ...] = SHAPES
    peg_apothem_m: float = Field(0.009, gt=0.003, lt=0.02, description="centre to flat (radius for round)")
    peg_length_m: float = Field(0.035, gt=0.01)
    chamfer_m: float = Field(0.001, gt=0)
    clearance_m: float = Field(0.0005, gt=0, description="diametral clearance of every hole")
    key_width_m: float = 0.005
    key_protrusion_m: float = 0.0045
    hole_depth_m: float = 0.015
    ring_width_m: float = 0.006
    patch_half_m: float = 0.024
    workspace_m: tuple[float, float, float, float] = (0.06, 0.34, 0.06, 0.26)
    min_separation_m: float = Field(0.062, description="between object centres")
    z_home_m: float = Field(0.13, description="TCP height above the table at Z = 0")
    friction: float = 0.2
    finger_friction: float = 1.0
    grip_force_n: float = 12.0
    peg_density: float = 2700.0
    dt_s: float = 1e-3


@dataclass
class ObjectPose:
    """A peg or hole on the table: centre (x, y) metres, yaw radians."""

    name: str
    shape: Shape
    kind: Literal["peg", "hole"]
    xy: np.ndarray
    yaw: float


@dataclass
class GantryScene:
    """Pure data of one trial's scene."""

    cfg: GantrySceneConfig
    pegs: list[ObjectPose]
    holes: list[ObjectPose]

    @staticmethod
    def random(cfg: GantrySceneConfig, rng: np.random.Generator) -> "GantryScene":
        x0, x1, y0, y1 = cfg.workspace_m
        pts: list[np.ndarray] = []
        for _ in range(2 * len(cfg.shapes)):
            for _attempt in range(2000):
                p = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
                if all(np.linalg.norm(p - q) >= cfg.min_separation_m for q in pts):
                    pts.append(p)
                    break
            else:
                raise ConfigError("cannot place all pegs and holes apart: enlarge workspace_m or lower min_separation_m")
        pegs = [ObjectPose(f"peg_{s}", s, "peg", pts[2 * i], float(rng.uniform(0, 2 * np.pi)))
                for i, s in enumerate(cfg.shapes)]
        holes = [ObjectPose(f"hole_{s}", s, "hole", pts[2 * i + 1], float(rng.uniform(0, 2 * np.pi)))
                 for i, s in enumerate(cfg.shapes)]
        return GantryScene(cfg, pegs, holes)


def polygon(apothem: float, shape: Shape) -> np.ndarray:
    """(n, 2) vertices of the shape's polygon (without the key) for a given apothem."""
    n = _SIDES[shape]
    th = _PHASE[shape] + 2 * np.pi * np.arange(n) / n
    r = apothem / np.cos(np.pi / n)
    return np.column_stack([r * np.cos(th), r * np.sin(th)])


def peg_vertices(cfg: GantrySceneConfig, shape: Shape) -> np.ndarray:
    """(3n, 3) convex prism with the tip chamfer, peg frame (origin at the tip centre, z up)."""
    a, c, L = cfg.peg_apothem_m, cfg.chamfer_m, cfg.peg_length_m
    tip = polygon(a - c, shape)
    full = polygon(a, shape)
    n = len(full)
    return np.vstack([np.column_stack([tip, np.zeros(n)]), np.column_stack([full, np.full(n, c)]),
                      np.column_stack([full, np.full(n, L)])])


def key_box(cfg: GantrySceneConfig) -> tuple[np.ndarray, np.ndarray]:
    """(half sizes, centre) of the keyed peg's key in the peg frame: along +x, starting 5 mm above
    the tip so that the round body enters and centres first."""
    a = cfg.peg_apothem_m
    x_in, x_out = a - 0.001, a + cfg.key_protrusion_m
    z0 = 0.005
    half = np.array([0.5 * (x_out - x_in), 0.5 * cfg.key_width_m, 0.5 * (cfg.peg_length_m - z0)])
    return half, np.array([0.5 * (x_in + x_out), 0.0, 0.5 * (cfg.peg_length_m + z0)])


def hole_boxes(cfg: GantrySceneConfig, shape: Shape) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """(half sizes (3,), centre (3,), yaw) of each box of a hole module in the hole frame
    (origin at the bore's bottom centre on the table, z up): ring + patch (+ key slot)."""
    R = cfg.peg_apothem_m + 0.5 * cfg.clearance_m
    w = cfg.ring_width_m if shape != "keyed" else cfg.ring_width_m + 0.005
    d, P = cfg.hole_depth_m, cfg.patch_half_m
    n = _SIDES[shape]
    half_t = (R + w) * np.tan(np.pi / n)
    boxes = []
    ks = 0.5 * cfg.key_width_m + 0.5 * cfg.clearance_m  # slot half width
    x_bot = cfg.peg_apothem_m + cfg.key_protrusion_m + 0.5 * cfg.clearance_m  # slot bottom
    for i in range(n):
        th = _PHASE[shape] + np.pi / n + 2 * np.pi * i / n  # face normal direction
        if shape == "keyed" and abs(np.sin(th)) * R < ks + half_t and np.cos(th) > 0:
            continue  # the slot's segments
        c = (R + 0.5 * w) * np.array([np.cos(th), np.sin(th)])
        boxes.append((np.array([0.5 * w, half_t, 0.5 * d]), np.array([c[0], c[1], 0.5 * d]), th))
    if shape == "keyed":
        x_in = np.sqrt(R**2 - ks**2)
        x_out = R + w
        wall = 0.004
        for s in (1, -1):
            boxes.append((np.array([0.5 * (x_out - x_in), 0.5 * wall, 0.5 * d]),
                          np.array([0.5 * (x_in + x_out), s * (ks + 0.5 * wall), 0.5 * d]), 0.0))
        boxes.append((np.array([0.5 * (x_out - x_bot), ks + 1e-4, 0.5 * d]),
                      np.array([0.5 * (x_bot + x_out), 0.0, 0.5 * d]), 0.0))
    # patch: a square frame |x| >= a or |y| >= a around the ring, flush with its top; its inner
    # edge clears the bore (and the slot), its inner corners lie inside the ring's outer polygon
    bore = polygon(R, shape)
    extent = max(np.abs(bore).max(), x_bot if shape == "keyed" else 0.0)
    a = extent + 3e-4
    normals = _PHASE[shape] + np.pi / n + 2 * np.pi * np.arange(n) / n
    if np.max(a * (np.abs(np.cos(normals)) + np.abs(np.sin(normals)))) > (R + w) * 0.999:
        raise ConfigError(f"hole module of shape {shape}: ring_width_m too small for the patch frame")
    if P <= R + w:
        raise ConfigError(f"patch_half_m={P} must exceed the ring's outer size {R + w:.4f} m")
    hs = 0.5 * (P - a)
    for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        if sx:
            boxes.append((np.array([hs, P, 0.5 * d]), np.array([sx * 0.5 * (P + a), 0.0, 0.5 * d]), 0.0))
        else:
            boxes.append((np.array([a, hs, 0.5 * d]), np.array([0.0, sy * 0.5 * (P + a), 0.5 * d]), 0.0))
    return boxes


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(0.5 * yaw), 0.0, 0.0, np.sin(0.5 * yaw)])


def build_model(scene: GantryScene, rig=None):
    """Compile the MuJoCo model of a scene; ``rig(spec)`` adds what a renderer needs (cameras,
    light, materials: ``sensors.mujoco_gray.rig``) before the compile."""
    import mujoco

    cfg = scene.cfg
    mat = ContactMaterial(friction=cfg.friction, solimp=(0.95, 0.99, 0.0005))
    spec = mujoco.MjSpec()
    spec.option.timestep = cfg.dt_s
    spec.option.solver = mujoco.mjtSolver.mjSOL_NEWTON
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.ccd_tolerance = 1e-10
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    wb = spec.worldbody

    def geom_box(body, name, half, pos, yaw, rgba, contype=WORK_BIT, conaff=0, material=mat):
        g = body.add_geom()
        g.name, g.type = name, mujoco.mjtGeom.mjGEOM_BOX
        g.size, g.pos, g.quat = half, pos, _yaw_quat(yaw)
        g.rgba, g.contype, g.conaffinity = rgba, contype, conaff
        material.apply(g)
        return g

    geom_box(wb, "table", [0.25, 0.2, 0.01], [0.2, 0.16, -0.01], 0.0, (0.3, 0.3, 0.3, 1))
    for h in scene.holes:
        b = wb.add_body()
        b.name = h.name
        b.pos = [h.xy[0], h.xy[1], 0.0]
        b.quat = _yaw_quat(h.yaw)
        for k, (half, c, yaw) in enumerate(hole_boxes(cfg, h.shape)):
            geom_box(b, f"{h.name}_box{k}", half, c, yaw, (0.75, 0.75, 0.75, 1))
    for p in scene.pegs:
        b = wb.add_body()
        b.name = p.name
        b.pos = [p.xy[0], p.xy[1], 0.0]
        b.quat = _yaw_quat(p.yaw)
        j = b.add_freejoint()
        j.name = f"{p.name}_free"
        mesh = spec.add_mesh()
        mesh.name = f"{p.name}_mesh"
        mesh.uservert = peg_vertices(cfg, p.shape).ravel()
        g = b.add_geom()
        g.name, g.type, g.meshname = f"{p.name}_body", mujoco.mjtGeom.mjGEOM_MESH, mesh.name
        g.rgba, g.contype, g.conaffinity, g.density = (0.9, 0.9, 0.9, 1), PEG_BIT, WORK_BIT | PEG_BIT | FINGER_BIT, cfg.peg_density
        mat.apply(g)
        if p.shape == "keyed":
            half, c = key_box(cfg)
            k = geom_box(b, f"{p.name}_key", half, c, 0.0, (0.9, 0.9, 0.9, 1), PEG_BIT, WORK_BIT | PEG_BIT | FINGER_BIT)
            k.density = cfg.peg_density
    # the gantry: X carriage -> Y carriage -> Z head -> roll -> two fingers
    finger_mat = ContactMaterial(friction=cfg.finger_friction, solimp=(0.95, 0.99, 0.0005))
    bx = wb.add_body(); bx.name = "carriage_x"; bx.gravcomp = 1
    bx.pos = [0, 0, cfg.z_home_m]
    by = bx.add_body(); by.name = "carriage_y"; by.gravcomp = 1
    bz = by.add_body(); bz.name = "head"; bz.gravcomp = 1
    br = bz.add_body(); br.name = "roll"; br.gravcomp = 1
    for body, jname, jtype, axis, mass in ((bx, "x", "slide", [1, 0, 0], 4.0), (by, "y", "slide", [0, 1, 0], 2.0),
                                           (bz, "z", "slide", [0, 0, -1], 1.0), (br, "roll", "hinge", [0, 0, 1], 0.3)):
        j = body.add_joint()
        j.name = jname
        j.type = mujoco.mjtJoint.mjJNT_SLIDE if jtype == "slide" else mujoco.mjtJoint.mjJNT_HINGE
        j.axis = axis
        j.armature = 0.01 if jtype == "hinge" else 1.0
        body.mass = mass
        body.inertia = [0.01, 0.01, 0.01] if jtype == "slide" else [1e-3, 1e-3, 1e-3]
    for side, s in (("left", 1), ("right", -1)):
        f = br.add_body(); f.name = f"finger_{side}"; f.gravcomp = 1
        f.mass, f.inertia = 0.05, [1e-5, 1e-5, 1e-5]
        j = f.add_joint()
        j.name = f"finger_{side}"
        j.type = mujoco.mjtJoint.mjJNT_SLIDE
        j.axis = [0, s, 0]
        j.armature = 0.05
        j.damping = [5.0, 0.0, 0.0]
        geom_box(f, f"finger_{side}_pad", [0.006, 0.002, 0.009], [0, s * 0.002, 0.0], 0.0, (0.2, 0.2, 0.25, 1),
                 FINGER_BIT, PEG_BIT, finger_mat)
    kp = {"x": 4e4, "y": 4e4, "z": 4e4, "roll": 40.0}
    kv = {"x": 2 * np.sqrt(4e4 * 6.0), "y": 2 * np.sqrt(4e4 * 3.0), "z": 2 * np.sqrt(4e4 * 2.0), "roll": 2.0}
    for jn in ("x", "y", "z", "roll"):
        a = spec.add_actuator()
        a.name, a.target, a.trntype = jn, jn, mujoco.mjtTrn.mjTRN_JOINT
        a.gaintype, a.biastype = mujoco.mjtGain.mjGAIN_FIXED, mujoco.mjtBias.mjBIAS_AFFINE
        a.gainprm[0] = kp[jn]
        a.biasprm[1], a.biasprm[2] = -kp[jn], -kv[jn]
    for side in ("left", "right"):
        a = spec.add_actuator()
        a.name, a.target, a.trntype = f"finger_{side}", f"finger_{side}", mujoco.mjtTrn.mjTRN_JOINT
        a.gaintype, a.biastype = mujoco.mjtGain.mjGAIN_FIXED, mujoco.mjtBias.mjBIAS_AFFINE
        a.gainprm[0] = 2000.0
        a.biasprm[1] = -2000.0
        a.forcelimited = True
        a.forcerange = [-cfg.grip_force_n, cfg.grip_force_n]
    if rig is not None:
        rig(spec)
    return spec.compile()


class GantrySim:
    """The stateful simulation of one scene: executes driver commands, reports the truth."""

    def __init__(self, scene: GantryScene, kin: GantryKinematicsConfig = GantryKinematicsConfig(),
                 settle_s: float = 0.3, rig=None) -> None:
        import mujoco

        self._mj = mujoco
        self.scene = scene
        self.kin = kin
        self.model = build_model(scene, rig)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._act = {n: m.actuator(n).id for n in ("x", "y", "z", "roll", "finger_left", "finger_right")}
        self._qadr = {n: m.jnt_qposadr[m.joint(n).id] for n in ("x", "y", "z", "roll", "finger_left", "finger_right")}
        self._dadr = {n: m.jnt_dofadr[m.joint(n).id] for n in self._qadr}
        self._open = kin.finger_open_m
        self.data.ctrl[self._act["finger_left"]] = self._finger_q(self._open)
        self.data.ctrl[self._act["finger_right"]] = self._finger_q(self._open)
        self.data.qpos[self._qadr["finger_left"]] = self._finger_q(self._open)
        self.data.qpos[self._qadr["finger_right"]] = self._finger_q(self._open)
        mujoco.mj_forward(m, self.data)
        self.steps = 0
        self.step_for(settle_s)

    def _finger_q(self, opening: float) -> float:
        # joint 0: the pad's inner face on the roll axis; opening = inner face distance from the axis
        return opening

    def step_for(self, t_s: float) -> None:
        n = max(1, int(round(t_s / self.model.opt.timestep)))
        self._mj.mj_step(self.model, self.data, nstep=n)
        self.steps += n

    def execute(self, cmd: Command) -> None:
        """Run one driver command to completion (ramp, then settle)."""
        d = self.data
        if cmd.kind == "pulses":
            i = AXES.index(cmd.channel)
            a = self._act[cmd.channel]
            start = float(d.ctrl[a])
            target = start + pulses_to_m(cmd.count, self.kin.pitch_m[i], self.kin.pulses_per_rev)
            self._ramp(a, start, target, self.kin.speed_m_s(cmd.channel))
            self._settle(cmd.channel, target, 2e-5)
        elif cmd.channel == "roll":
            a = self._act["roll"]
            target = servo_to_angle(cmd.count, self.kin)
            self._ramp(a, float(d.ctrl[a]), target, np.radians(300.0))
            self._settle("roll", target, np.radians(0.02))
        elif cmd.channel == "grip":
            q = self._finger_q(finger_opening_m(cmd.count, self.kin))
            for side in ("finger_left", "finger_right"):
                d.ctrl[self._act[side]] = q
            self.step_for(0.4)
        else:
            raise RobotError(f"unknown command channel {cmd.channel!r}")

    def _ramp(self, a: int, start: float, target: float, speed: float) -> None:
        dt = self.model.opt.timestep
        chunk = 4  # set-point updates every 4 ms
        n = int(np.ceil(abs(target - start) / (speed * dt * chunk)))
        for k in range(1, n + 1):
            self.data.ctrl[a] = start + (target - start) * k / n
            self._mj.mj_step(self.model, self.data, nstep=chunk)
        self.data.ctrl[a] = target
        self.steps += n * chunk

    def _settle(self, joint: str, target: float, tol: float, t_max: float = 1.0) -> None:
        dt = self.model.opt.timestep
        qadr, dadr = self._qadr[joint], self._dadr[joint]
        for _ in range(int(t_max / dt / 10)):
            self._mj.mj_step(self.model, self.data, nstep=10)
            self.steps += 10
            if abs(self.data.qpos[qadr] - target) < tol and abs(self.data.qvel[dadr]) < 1e-3:
                return

    # --- truth ---
    def peg_pose(self, name: str) -> tuple[np.ndarray, float, np.ndarray]:
        """(position of the tip centre (3,), yaw, rotation (3, 3)) of a peg."""
        b = self.data.body(name)
        R = b.xmat.reshape(3, 3)
        return b.xpos.copy(), float(np.arctan2(R[1, 0], R[0, 0])), R.copy()

    def tcp_world(self) -> np.ndarray:
        return self.data.body("roll").xpos.copy()

    def insertion_depth(self, peg: str, hole: ObjectPose) -> tuple[float, float]:
        """(depth of the peg tip below the hole's entry plane, lateral offset from the hole axis), m."""
        p, _, _ = self.peg_pose(peg)
        return float(self.scene.cfg.hole_depth_m - p[2]), float(np.linalg.norm(p[:2] - hole.xy))

    def geoms_for_render(self) -> list[tuple[np.ndarray, np.ndarray, float, str]]:
        """Triangle meshes of every geom at its current pose: (vertices (V, 3) world, faces (F, 3),
        gray albedo, name). Boxes and meshes (the only geom types this scene uses)."""
        import mujoco

        m, d = self.model, self.data
        out = []
        for gid in range(m.ngeom):
            R = d.geom_xmat[gid].reshape(3, 3)
            p = d.geom_xpos[gid]
            name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, gid) or f"geom{gid}"
            if m.geom_type[gid] == mujoco.mjtGeom.mjGEOM_BOX:
                V, F = box_mesh(m.geom_size[gid])
            elif m.geom_type[gid] == mujoco.mjtGeom.mjGEOM_MESH:
                mid = m.geom_dataid[gid]
                va, vn = m.mesh_vertadr[mid], m.mesh_vertnum[mid]
                fa, fn = m.mesh_faceadr[mid], m.mesh_facenum[mid]
                V = m.mesh_vert[va:va + vn].astype(np.float64)
                F = m.mesh_face[fa:fa + fn].astype(np.int64)
            else:
                continue
            out.append((V @ R.T + p, F, float(np.mean(m.geom_rgba[gid][:3])), name))
        return out


def box_mesh(half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
    V = s * np.asarray(half)[:3]
    F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return V, F
