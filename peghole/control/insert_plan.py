"""How deep a peg goes into one hole, and whether the peg and gripper at hand can do it at all.

The seed (section 4.4) engages 1 mm on detection and inserts 7 mm, whatever the hole; that times
out on a 5 mm plate and calls a 62 mm bore done at 7 mm. Here the insertion is the hole's own
(all depths are the peg tip's, below the entry face, along the hole axis, metres):

* target: a stated ``Hole.insert_depth``; else a through hole's whole depth (the plate's
  thickness: the tip reaches the far face) and a blind hole's ``insert_fraction`` of its depth;
* success (what the judge counts as inserted): the target less ``min(2 mm, 20 %)`` of it — the
  seed's 9 mm target and 7 mm task, scaled (a 3 mm plate: 2.4 mm; a 50 mm bore: 48 mm);
* seated (a stall this deep is not a jam): a quarter of the way from success to the target;
* engage: the seed's 1 mm, at most a third of the target.

Refused before any motion (``InsertionRefused``, with the fix), on the peg and gripper:

* the peg's diameter outside the gripper's stroke (Franka hand: 0-80 mm; below 2 mm the pads do
  not hold it);
* the insertion deeper than the stick-out allows: the fingers reach ``finger_beyond_tcp_m``
  (10 mm, measured on franky-sim's finger meshes) past the TCP, so they would touch the entry face
  unless ``stickout − 10 mm − 2 mm`` covers the target;
* the peg too short for the grasp: the pads reach 9 mm behind the TCP, so ``peg_length`` must
  exceed ``stickout + 9 mm``;
* given the part's mesh: the hand (body and fingers as boxes, swept down the hole axis) would
  touch the part at every turn about the axis (``check_hand_clearance``: "unreachable: the
  hand would touch the part"); the turns that clear it are kept in the plan.

The search (``search_config``): the spiral's pitch from the capture radius, and — given the
estimate's stated ``sigma_m`` / ``yaw_sigma_deg`` — its radius, timeout and rotation search from
them (``control.search_plan``); a search longer than ``skill.search.max_search_s`` is refused here.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from peghole.cad.workpiece import Hole
from peghole.control.search_plan import (WIDE_SWEEP_PRESS_RATIO, SearchRegion, face_radius_m, search_region,
                                         spiral_path_m, yaw_sweep)
from peghole.control.skill_config import SkillConfig
from peghole.errors import InsertionRefused

SEED_TARGET_M = 0.009  # the seed's 1 mm drop + 1 mm engage + 7 mm insertion
SUCCESS_MARGIN_M, SUCCESS_MARGIN_SHARE = 0.002, 0.2
WORKSPACE_MARGIN_M = 0.005  # a scaled search's workspace limit: its radius plus this (grasp offset, sway)


@dataclass(frozen=True)
class GripperSpec:
    """The parallel gripper holding the peg (metres): the Franka hand by default."""

    min_diameter_m: float = 0.002
    max_diameter_m: float = 0.080  # the hand's stroke: 2 x 40 mm
    finger_beyond_tcp_m: float = 0.010  # fingertips past the TCP along its z (franky-sim meshes: 9.8 mm)
    pad_behind_tcp_m: float = 0.009  # pads reach this far behind the TCP
    face_clearance_m: float = 0.002  # fingertips at least this far from the entry face, fully inserted


FRANKA_HAND = GripperSpec()


@dataclass(frozen=True)
class InsertionPlan:
    """One hole's insertion (metres, tip below the entry face)."""

    hole: str
    target_m: float
    success_m: float
    seated_m: float
    engage_m: float
    max_depth_m: float  # the deepest the grasp allows
    free_yaws_deg: tuple[float, ...] | None = None  # turns of the hand about the axis that clear the part (None: not checked)
    capture_m: float | None = None  # the peg-centre offset a drop still catches: clearance / 2 + the peg's chamfer
    region: SearchRegion | None = None  # the search scaled by the estimate's stated sigma (control.search_plan)
    yaw_sigma_deg: float | None = None  # a square/rect estimate's stated yaw sigma
    sigma_m: float | None = None  # the estimate's stated position sigma
    symmetry: int = 0  # the opening's (4 square, 2 rect, 0 round)

    def skill_config(self, skill: SkillConfig) -> SkillConfig:
        """The skill's settings for this hole: ``insert.depth_m`` (the stroke after the search's
        drop and the engage), ``insert.seated_m`` and an insert timeout long enough for the
        stroke; a depth or seated value the user set (not None) wins."""
        cfg = skill.insert
        depth = cfg.depth_m if cfg.depth_m is not None else max(self.target_m - skill.search.drop_m - self.engage_m,
                                                                 1e-4)
        t_move = 0.05 + 1.875 * (self.engage_m + depth) / cfg.speed_m_s
        insert = cfg.model_copy(update={
            "engage_m": self.engage_m, "depth_m": depth,
            "seated_m": cfg.seated_m if cfg.seated_m is not None else self.seated_m,
            "timeout_s": max(cfg.timeout_s, t_move + 2.0)})
        update = {"insert": insert, "search": self.search_config(skill.search)}
        if self.region is not None:  # the tip may go as far from the estimated axis as the search does
            update["limits"] = skill.limits.model_copy(update={
                "workspace_m": max(skill.limits.workspace_m, self.region.reach_m + WORKSPACE_MARGIN_M)})
        amp, hz = yaw_sweep(skill.yaw_search_deg, skill.yaw_search_hz, self.yaw_sigma_deg, skill.search.sigma_k,
                            self.symmetry)
        if amp != skill.yaw_search_deg:  # a stated yaw sigma beyond the configured sweep (issue #17)
            update |= {"yaw_search_deg": amp, "yaw_search_hz": hz}
            update |= self.yaw_stations(skill, update["search"], 1.0 / hz)
        return skill.model_copy(update=update)

    def yaw_stations(self, skill: SkillConfig, search, sweep_s: float) -> dict:
        """A widened yaw sweep's settings: it presses at ``WIDE_SWEEP_PRESS_RATIO`` of the press
        (at 6 N a peg turned on its corners walks off the spot), and the spiral stops for one
        sweep every two capture radii of its path (``yaw_station_m``; 1 mm without a capture)
        out to k sigma + a capture radius (the stated position uncertainty; 1 mm without one);
        the search's timeout grows by the stations' sweeps."""
        cap = self.capture_m if self.capture_m is not None else 0.0005
        step = 2.0 * cap
        k = skill.search.sigma_k or 3.0
        radius = k * (self.sigma_m if self.sigma_m is not None else 0.00033) + cap
        n = int(spiral_path_m(min(radius, search.spiral.max_radius_m), search.spiral.pitch_m) // step)
        return {"yaw_sweep_press_ratio": min(skill.yaw_sweep_press_ratio, WIDE_SWEEP_PRESS_RATIO),
                "yaw_station_m": step, "yaw_station_radius_m": radius,
                "search": search.model_copy(update={"timeout_s": search.timeout_s + (n + 1) * sweep_s})}

    def search_config(self, search):
        """The spiral for this peg and hole: its turns at most ``capture_pitch_ratio`` capture
        radii apart (a sharp peg in a tight hole is caught only close to the centre: a 1 mm pitch
        steps over it), and the search timeout stretched by as much as the spiral's path grows
        (its length to a radius R is ~ pi R^2 / pitch); unchanged without a capture or ratio."""
        ratio = search.capture_pitch_ratio
        if self.capture_m is not None and ratio is not None and ratio * self.capture_m < search.spiral.pitch_m:
            pitch = ratio * self.capture_m
            spiral = search.spiral.model_copy(update={"pitch_m": pitch})
            search = search.model_copy(update={"spiral": spiral,
                                               "timeout_s": search.timeout_s * search.spiral.pitch_m / pitch})
        if self.region is None:  # no stated uncertainty beyond the configured spiral
            return search
        # the stated uncertainty's region: the spiral out to its radius (or the Lissajous figure
        # grown to it), the timeout its budget
        timeout = max(search.timeout_s, self.region.budget_s)
        if self.region.lissajous is not None:  # its budget as planned (the pitch stretch above is the spiral's)
            return search.model_copy(update={"lissajous": self.region.lissajous, "timeout_s": self.region.budget_s})
        spiral = search.spiral.model_copy(update={"max_radius_m": self.region.radius_m,
                                                  "speed_m_s": self.region.speed_m_s})
        return search.model_copy(update={"spiral": spiral, "timeout_s": timeout})


def insertion_target(hole: Hole) -> float:
    """The stated insertion depth, or a through hole's depth, or a blind hole's fraction (m)."""
    if hole.insert_depth is not None:
        return float(hole.insert_depth)
    return float(hole.depth if hole.through else hole.insert_fraction * hole.depth)


def plan_insertion(hole: Hole, peg_diameter_m: float, peg_length_m: float, stickout_m: float,
                   skill: SkillConfig | None = None, gripper: GripperSpec = FRANKA_HAND,
                   mesh=None, peg_chamfer_m: float | None = None, sigma_m: float | None = None,
                   yaw_sigma_deg: float | None = None) -> InsertionPlan:
    """The insertion of a peg (``peg_diameter_m``, ``peg_length_m``) held ``stickout_m`` beyond the
    TCP into ``hole`` (see the module docstring), or ``InsertionRefused`` with the reason and fix.
    ``mesh``: the part (its frame, as ``hole``): the hand's clearance is checked too.
    ``peg_chamfer_m``: the peg tip's chamfer; with it the plan states its capture radius.
    ``sigma_m`` / ``yaw_sigma_deg``: the estimate's stated uncertainty; the search region and its
    budget scale with it (``control.search_plan``; with ``mesh``, clamped to the hole's own face),
    and a budget over ``skill.search.max_search_s`` is refused."""
    skill = skill or SkillConfig()
    cfg = skill.insert
    g = gripper
    if not g.min_diameter_m <= peg_diameter_m <= g.max_diameter_m:
        raise InsertionRefused(
            f"hole {hole.name!r}: its peg (diameter {peg_diameter_m * 1e3:.1f} mm) is outside the gripper's range "
            f"{g.min_diameter_m * 1e3:.0f}-{g.max_diameter_m * 1e3:.0f} mm; use another gripper or skip this hole")
    if peg_length_m < stickout_m + g.pad_behind_tcp_m:
        raise InsertionRefused(
            f"hole {hole.name!r}: the peg ({peg_length_m * 1e3:.0f} mm) is too short to be held {stickout_m * 1e3:.0f} mm "
            f"out of the fingers (the pads reach {g.pad_behind_tcp_m * 1e3:.0f} mm behind the TCP); set "
            f"workcell.peg_length_m >= {(stickout_m + g.pad_behind_tcp_m) * 1e3:.0f} mm or a smaller "
            "workcell.grasp.stickout_m")
    max_depth = stickout_m - g.finger_beyond_tcp_m - g.face_clearance_m
    target = insertion_target(hole)
    if cfg.depth_m is not None:  # the user's fixed stroke (seed style: drop + engage + depth)
        target = skill.search.drop_m + cfg.engage_m + cfg.depth_m
    if target > max_depth + 1e-9:
        need = target + g.finger_beyond_tcp_m + g.face_clearance_m
        kind = "through" if hole.through else "blind"
        raise InsertionRefused(
            f"hole {hole.name!r} ({kind}, {hole.depth * 1e3:.1f} mm deep) needs the peg {target * 1e3:.1f} mm in, but "
            f"held {stickout_m * 1e3:.0f} mm out of the fingers it can go only {max(max_depth, 0.0) * 1e3:.1f} mm "
            f"before the fingertips touch the part; set workcell.grasp.stickout_m >= {need * 1e3:.0f} mm (and "
            f"workcell.peg_length_m >= {(need + g.pad_behind_tcp_m) * 1e3:.0f} mm) or state a shallower "
            "insert_depth for the hole")
    margin = min(SUCCESS_MARGIN_M, SUCCESS_MARGIN_SHARE * target)
    success = target - margin
    plan = InsertionPlan(hole=hole.name, target_m=target, success_m=success, seated_m=success + 0.25 * margin,
                         engage_m=min(cfg.engage_m, target / 3.0), max_depth_m=max_depth,
                         capture_m=None if peg_chamfer_m is None
                         else 0.5 * max(hole.diameter - peg_diameter_m, 0.0) + peg_chamfer_m)
    plan = replace(plan, yaw_sigma_deg=yaw_sigma_deg, symmetry=hole.symmetry, sigma_m=sigma_m)
    if sigma_m is not None:
        search = plan.search_config(skill.search)  # the capture pitch first: the region's spiral runs at it
        wanted = (skill.search.sigma_k or 0.0) * sigma_m
        near = (face_radius_m(mesh, hole, 0.5 * peg_diameter_m)
                if mesh is not None and wanted > search.spiral.max_radius_m else None)
        plan = replace(plan, region=search_region(search, sigma_m, search.spiral.pitch_m, near, hole.name))
    if mesh is not None:
        plan = replace(plan, free_yaws_deg=tuple(check_hand_clearance(mesh, hole, plan, stickout_m, peg_diameter_m,
                                                                      gripper)))
    return plan


# --- the hand against the part ----------------------------------------------------------------------------
#: The Franka hand in its TCP frame (z along the peg, towards the tip; y across the fingers),
#: boxes (half sizes (3,), centre (3,)), metres, from franky-sim's collision meshes (their bounding
#: boxes at the grasp): the hand body, and each finger for an opening ``o`` (pad face at y = ±o).
HAND_BODY = (np.array([0.032, 0.106, 0.0493]), np.array([0.0, 0.0, -0.0817]))
FINGER_HALF = np.array([0.0105, 0.0142, 0.0283])
FINGER_Z = -0.0185  # centre along z: the fingers span z -0.0467 .. +0.0098
APPROACH_SWEEP_M = 0.10  # the hand comes down the hole axis from this much higher


def hand_boxes(opening_m: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """The hand body and the two fingers (half sizes, centre) in the TCP frame for a finger
    opening ``opening_m`` (each pad's face this far from the peg axis)."""
    y = opening_m - 0.0015 + FINGER_HALF[1]
    return [HAND_BODY, (FINGER_HALF, np.array([0.0, y, FINGER_Z])), (FINGER_HALF, np.array([0.0, -y, FINGER_Z]))]


def hand_collisions(mesh, hole: Hole, target_m: float, stickout_m: float, opening_m: float,
                    yaws_deg=tuple(range(0, 180, 15))) -> dict[float, float]:
    """{yaw about the hole axis (deg): volume (m³) of the part inside the hand's swept boxes} for
    the hand fully inserted (the tip ``target_m`` in) and every position on the way down the
    axis (``APPROACH_SWEEP_M``): each box is extended back along the axis by the sweep. The hand
    is symmetric under a half turn, so yaws in [0, 180) cover every grasp. 0 = no contact."""
    from peghole import spatial

    solid = part_solid(mesh)
    T_part_hole = hole.frame()
    # TCP frame: z along -axis (into the hole), at the tip less the stick-out
    flip = spatial.transform_from(spatial.rotvec_to_matrix([np.pi, 0.0, 0.0]))
    T_part_tcp = [T_part_hole @ spatial.transform_from(spatial.rotvec_to_matrix([0.0, 0.0, np.radians(yaw)]),
                                                       [0.0, 0.0, stickout_m - target_m]) @ flip for yaw in yaws_deg]
    vols = hand_inside_many_m3(solid, T_part_tcp, opening_m, APPROACH_SWEEP_M)
    return {float(yaw): float(v) for yaw, v in zip(yaws_deg, vols)}


def part_solid(mesh):
    """The part's mesh (part frame) as a manifold3d solid, for ``hand_inside_many_m3``."""
    import manifold3d

    return manifold3d.Manifold(manifold3d.Mesh(vert_properties=np.asarray(mesh.vertices, np.float32),
                                               tri_verts=np.asarray(mesh.faces, np.uint32)))


_BOX_SIGNS = np.array([[a, b, c] for a in (-1.0, 1.0) for b in (-1.0, 1.0) for c in (-1.0, 1.0)])


def hand_inside_many_m3(solid, T_part_tcp, opening_m: float, sweep_m: float = 0.0) -> np.ndarray:
    """Volume (m³) of the part ``solid`` (``part_solid``) inside the hand's boxes (``hand_boxes``)
    at each of the TCP poses ``T_part_tcp`` (a list of 4x4): (n,), each box extended back along
    the TCP's z by ``sweep_m`` (the way down the axis).

    Per box, the part is first cut to the box's reach over all poses (the axis-aligned bounds
    of its corners, 1 mm more), once: a box's intersection with the part is its intersection
    with that piece (the box lies inside the bounds), but costs a few hundred triangles instead
    of the part's tens of thousands (the panel, 217 poses in contact: 2.5 s -> 0.14 s)."""
    import manifold3d

    from peghole import spatial

    poses = [np.asarray(T, float) for T in T_part_tcp]
    vol = np.zeros(len(poses))
    if not poses:
        return vol
    for half, centre in hand_boxes(opening_m):
        h = half.copy()
        h[2] += 0.5 * sweep_m
        T_part_box = [T @ spatial.transform_from(p=centre - np.array([0.0, 0.0, 0.5 * sweep_m])) for T in poses]
        corners = np.vstack([spatial.apply(T, _BOX_SIGNS * h) for T in T_part_box])
        lo, hi = corners.min(axis=0) - 1e-3, corners.max(axis=0) + 1e-3
        reach = manifold3d.Manifold.cube(tuple(hi - lo), False).translate(tuple(lo))
        piece = manifold3d.Manifold((solid ^ reach).to_mesh())  # evaluated once, not again in every box's CSG
        if piece.is_empty():
            continue
        for i, T in enumerate(T_part_box):
            box = manifold3d.Manifold.cube(tuple(2 * h), True).transform(T[:3, :4])
            vol[i] += float((piece ^ box).volume())
    return vol


def hand_turn_deg(free_yaws_deg) -> float | None:
    """The turn of the hand about the hole axis (deg, in the hole frame, mod 180: the hand is
    symmetric under a half turn) to insert at: the middle of the longest run of free turns
    (``check_hand_clearance``'s, every 15 deg), so the hand keeps the most room on either side;
    None when the hand was not checked or every turn is free (any turn will do)."""
    if free_yaws_deg is None:
        return None
    free = sorted({float(y) % 180.0 for y in free_yaws_deg})
    step = 15.0
    if len(free) * step >= 180.0:
        return None
    runs, start, prev = [], free[0], free[0]  # runs of consecutive free turns, the circle closed at 180
    for y in free[1:]:
        if y - prev > step + 1e-9:
            runs.append((start, prev))
            start = y
        prev = y
    runs.append((start, prev))
    if len(runs) > 1 and runs[0][0] < 1e-9 and runs[-1][1] > 180.0 - step - 1e-9:  # wraps through 0
        runs = [(runs[-1][0], runs[0][1] + 180.0)] + runs[1:-1]
    a, b = max(runs, key=lambda r: r[1] - r[0])
    return (0.5 * (a + b)) % 180.0


def check_hand_clearance(mesh, hole: Hole, plan: InsertionPlan, stickout_m: float, peg_diameter_m: float,
                         gripper: GripperSpec = FRANKA_HAND) -> list[float]:
    """The yaws (deg, about the hole axis) at which the hand clears the part all the way in;
    ``InsertionRefused`` ("unreachable: the hand would touch the part") when there is none."""
    opening = min(0.5 * gripper.max_diameter_m, 0.5 * peg_diameter_m)
    hits = hand_collisions(mesh, hole, plan.target_m, stickout_m, opening)
    free = [y for y, v in hits.items() if v < 1e-9]
    if not free:
        raise InsertionRefused(
            f"hole {hole.name!r}: unreachable: the hand would touch the part at every turn about the hole axis "
            f"(the least overlap {min(hits.values()) * 1e9:.0f} mm³), going {plan.target_m * 1e3:.1f} mm in with the "
            f"peg {stickout_m * 1e3:.0f} mm out of the fingers; a longer stick-out (workcell.grasp.stickout_m) "
            "lifts the hand above what stands beside the hole")
    return free
