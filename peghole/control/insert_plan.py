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
  exceed ``stickout + 9 mm``.
"""

from __future__ import annotations

from dataclasses import dataclass

from peghole.cad.workpiece import Hole
from peghole.control.skill_config import SkillConfig
from peghole.errors import InsertionRefused

SEED_TARGET_M = 0.009  # the seed's 1 mm drop + 1 mm engage + 7 mm insertion
SUCCESS_MARGIN_M, SUCCESS_MARGIN_SHARE = 0.002, 0.2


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
        return skill.model_copy(update={"insert": insert})


def insertion_target(hole: Hole) -> float:
    """The stated insertion depth, or a through hole's depth, or a blind hole's fraction (m)."""
    if hole.insert_depth is not None:
        return float(hole.insert_depth)
    return float(hole.depth if hole.through else hole.insert_fraction * hole.depth)


def plan_insertion(hole: Hole, peg_diameter_m: float, peg_length_m: float, stickout_m: float,
                   skill: SkillConfig | None = None, gripper: GripperSpec = FRANKA_HAND) -> InsertionPlan:
    """The insertion of a peg (``peg_diameter_m``, ``peg_length_m``) held ``stickout_m`` beyond the
    TCP into ``hole`` (see the module docstring), or ``InsertionRefused`` with the reason and fix."""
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
    return InsertionPlan(hole=hole.name, target_m=target, success_m=success, seated_m=success + 0.25 * margin,
                         engage_m=min(cfg.engage_m, target / 3.0), max_depth_m=max_depth)
