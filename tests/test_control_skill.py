"""The insertion skill: its state machine on an ideal kinematic robot (pure: no MuJoCo), and
whole insertions in the simulated workcell (plate: success; a hole 20 mm off: timeout, retract)."""

from __future__ import annotations

import numpy as np
import pytest

from peghole.cell.insert_job import InsertJob, run_insert
from peghole.control.skill import InsertionSkill, SkillConfig, SurfacePlane
from peghole.robots.interface import RobotState
from peghole.errors import ControlError
from peghole.robots import Q_HOME, FR3Model


class KinematicRobot:
    """An ideal position-controlled arm (q follows the command exactly) whose torque sensors read
    the model's dynamics minus Jᵀ h_ext, with h_ext from a force field ``field(T_tip) -> f (3,)``."""

    def __init__(self, model: FR3Model, q0: np.ndarray, field=None, dt: float = 1e-3) -> None:
        self.model, self.field, self.dt = model, field, dt
        self.q, self.dq = q0.copy(), np.zeros(7)
        self.t, self.q_cmd, self.released = 0.0, q0.copy(), False
        self.tau = model.gravity(q0)

    def state(self) -> RobotState:
        return RobotState(self.q.copy(), self.dq.copy(), self.tau.copy(), self.t)

    def command(self, q_d, dq_d=None) -> None:
        self.q_cmd = np.asarray(q_d, float).copy()

    def step(self) -> None:
        dq_new = (self.q_cmd - self.q) / self.dt
        ddq = (dq_new - self.dq) / self.dt
        self.q, self.dq, self.t = self.q_cmd.copy(), dq_new, self.t + self.dt
        tau = self.model.mass_matrix(self.q) @ ddq + self.model.nonlinear_effects(self.q, self.dq)
        if self.field is not None:
            f = self.field(self.model.fk(self.q))
            tau = tau - self.model.jacobian(self.q)[:3].T @ f
        self.tau = tau

    def release(self) -> None:
        self.released = True


@pytest.fixture(scope="module")
def fr3():
    return FR3Model()


def _start_above(model, center, axis, height=0.02):
    from peghole.cell.insert_job import _ik_above

    class Est:
        pass

    est = Est()
    est.center, est.axis = center, axis
    return _ik_above(model, est, height)


CENTER = np.array([0.5, 0.05, 0.05])
AXIS = np.array([0.0, 0.0, 1.0])


@pytest.mark.slow
def test_no_surface_fails_no_contact_and_retracts(fr3):
    robot = KinematicRobot(fr3, _start_above(fr3, CENTER, AXIS))
    res = InsertionSkill(robot, fr3, CENTER, AXIS).run()
    phases = [p.phase for p in res.timeline]
    assert phases == ["approach", "contact", "retract"]
    assert not res.success and res.failure_reason.startswith("no_contact")
    assert res.retracted and not robot.released
    z_end = fr3.fk(robot.q)[2, 3]
    cfg = SkillConfig()
    # the guarded descent went standoff + overtravel below the standoff point, then retract_m back up
    assert z_end == pytest.approx(CENTER[2] + cfg.approach.standoff_m - cfg.approach.standoff_m
                                  - cfg.contact.overtravel_m + cfg.retract.distance_m, abs=2e-3)


def test_excessive_force_fails_and_retracts_out_of_contact(fr3):
    """Pressing harder (8 N) than the force limit allows (6 N, low-passed): the limit stops the
    search in contact; the skill retracts and ends with no force."""
    def floor(T):
        pen = CENTER[2] - T[2, 3]
        return np.array([0.0, 0.0, 10000.0 * pen]) if pen > 0 else np.zeros(3)

    cfg = SkillConfig()
    cfg.search.press_force_N = 8.0
    cfg.limits.force_N = 6.0
    robot = KinematicRobot(fr3, _start_above(fr3, CENTER, AXIS), floor)
    res = InsertionSkill(robot, fr3, CENTER, AXIS, cfg).run()
    assert not res.success and res.failure_reason.startswith("excessive_force")
    assert [p.phase for p in res.timeline] == ["approach", "contact", "search", "retract"]
    assert res.retracted and not robot.released
    assert fr3.fk(robot.q)[2, 3] > CENTER[2] + 0.02
    assert 6.0 < res.peak_force_N < 12.0


@pytest.mark.slow
def test_search_on_a_surface_without_a_hole_times_out(fr3):
    """A preloaded spring floor (2.5 N + 20 kN/m: it gives way 0.2 mm under the press; the ideal
    robot has no compliance of its own, so the floor supplies it) at the expected surface:
    contact is detected from the observer's force along n̂, the search presses and slides,
    never drops, and times out."""
    def floor(T):
        pen = CENTER[2] - T[2, 3]
        return np.array([0.0, 0.0, 2.5 + 20000.0 * pen]) if pen > 0 else np.zeros(3)

    cfg = SkillConfig()
    cfg.search.timeout_s = 1.5
    # eq. 19: the spiral's slow start on this ideal, compliance-free arm makes the stiff floor bounce
    # (the force collapses, a pause presses the peg 0.9 mm into the spring and reads it as a hole)
    cfg.search.pattern = "lissajous"
    robot = KinematicRobot(fr3, _start_above(fr3, CENTER, AXIS), floor)
    res = InsertionSkill(robot, fr3, CENTER, AXIS, cfg).run()
    assert [p.phase for p in res.timeline] == ["approach", "contact", "search", "retract"]
    assert res.failure_reason.startswith("timeout (search")
    lg = res.log.arrays()
    srch = lg["phase"] == 2
    # pressing: the estimated force along n̂ settles near the set press force (F = K_z · depth)
    f_late = lg["f_n"][srch][-500:]
    assert 0.6 * cfg.search.press_force_N < np.median(f_late) < 1.4 * cfg.search.press_force_N
    # the pattern moved the tip around the estimate by millimetres
    lateral = np.linalg.norm(lg["tip"][srch][:, :2] - CENTER[:2], axis=1)
    assert 0.002 < lateral.max() < 0.0085
    assert res.retracted


def test_surface_plane_fit_recovers_a_tilted_surface():
    rng = np.random.default_rng(2)
    n_true = np.array([np.sin(0.03), 0.0, -np.cos(0.03)])  # into the surface, 1.7° off -z
    origin = np.zeros(3)
    plane = SurfacePlane(origin, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, -1.0]))
    for _ in range(500):
        x, y = rng.uniform(-0.005, 0.005, 2)
        z = -(n_true[0] * x) / n_true[2]  # on the plane n·p = 0
        plane.add(np.array([x, y, z]) + rng.normal(0, 2e-6, 3))
    assert np.degrees(np.arccos(plane.normal() @ n_true)) < 0.05
    # 1 mm below the true plane (z = x tan 0.03) along the estimate's n̂ = −z
    _, _, depth = plane.coordinates(np.array([0.004, 0.0, 0.004 * np.tan(0.03) - 0.001]))
    assert depth == pytest.approx(0.001, abs=2e-5)


def test_skill_refuses_bad_estimates(fr3):
    robot = KinematicRobot(fr3, Q_HOME)
    with pytest.raises(ControlError, match="unit"):
        InsertionSkill(robot, fr3, CENTER, np.array([0.0, 0.0, 2.0]))
    with pytest.raises(ControlError, match="metres"):
        InsertionSkill(robot, fr3, CENTER * 1000.0, AXIS)


# --- in the simulated workcell ---------------------------------------------------------------------------
PLATE_JOB = dict(workpiece="plate", hole="p2", position_error_m=0.003, axis_error_deg=1.0, seed=0,
                 workcell={"grasp": {"offset_m": 0.0005, "tilt_deg": 0.5}}, start="above", record=False)


@pytest.mark.slow
def test_deterministic_insertion_into_the_plate_succeeds():
    r1 = run_insert(InsertJob(**PLATE_JOB))
    print(f"\nplate p2: {r1.success} search {r1.search_s:.2f} s, depth {r1.depth_mm:.2f} mm, peak f̂ "
          f"{r1.peak_force_n:.1f} N (true {r1.peak_true_force_n:.1f} N), RTF contact {r1.contact_real_time_factor:.2f}")
    assert r1.success and r1.failure_reason is None
    assert [p["phase"] for p in r1.timeline] == ["approach", "contact", "search", "engage", "insert", "release",
                                                 "retract"]
    assert 9.6 <= r1.depth_mm <= 12.1  # through the 12 mm plate (insert_plan: success at 12 less 2 mm)
    assert abs(r1.depth_estimated_mm - r1.depth_mm) < 0.6  # the controller's own depth agrees
    assert 0.0 < r1.search_s < 10.0
    # peaks are the millisecond knocks of the chamfer on the rim at search speed (the arm's ~10 kg)
    assert 1.0 < r1.peak_force_n < 120.0 and 1.0 < r1.peak_true_force_n < 150.0
    assert r1.out_of_contact
    r2 = run_insert(InsertJob(**PLATE_JOB))
    assert (r2.search_s, r2.depth_mm, r2.peak_force_n) == (r1.search_s, r1.depth_mm, r1.peak_force_n)


@pytest.mark.slow
def test_a_peg_creeping_in_a_tight_rough_bore_gets_its_push_back_and_seats():
    """The panel's steepest hole at 0.1 mm clearance, a sharp peg, friction 0.6 (the hard world's
    contact): near the target the spring's push faded with a desired held at the target, and the peg
    crept. Before the late push (LATE_PUSH_S) this seed timed out at 16.5 of 18 mm after 3.95 s of
    insert, and 9 of the 11 other seeds × frictions (0.45, 0.6) of the scratch sweep ran to the same
    3.95 s timeout before they counted as seated; with it all 12 seated in 1.65-2.19 s."""
    job = InsertJob(hole="h3", seed=2, start="above", record=False, position_error_m=0.0008, axis_error_deg=1.0,
                    workcell={"friction": 0.6, "clearance_m": 0.0001, "chamfer_m": 0.0001})
    r = run_insert(job)
    assert r.success, r.failure_reason
    ins = next(p for p in r.timeline if p["phase"] == "insert")
    assert ins["t_end_s"] - ins["t_start_s"] < 3.0  # robot time: the old run hit the 3.95 s timeout
    assert 16.5 < r.depth_mm < 18.5  # the 18 mm target (success at 16 mm), not past it


@pytest.mark.slow
def test_hole_20_mm_away_times_out_and_ends_retracted():
    job = InsertJob(**(PLATE_JOB | {"position_error_m": 0.020, "skill": {"search": {"pattern": "spiral"}}}))
    job.skill.search.timeout_s = 3.0
    r = run_insert(job)
    assert not r.success and r.failure_reason.startswith("timeout (search")
    assert [p["phase"] for p in r.timeline] == ["approach", "contact", "search", "retract"]
    assert r.out_of_contact
    assert r.depth_mm < -20.0  # the tip ended well above the entry face (retracted 40 mm)
    assert r.peak_true_force_n < 40.0


@pytest.mark.slow
def test_cli_insert_writes_the_json_fields(tmp_path):
    import json

    from typer.testing import CliRunner

    from peghole.cli import app

    out = tmp_path / "r.json"
    res = CliRunner().invoke(app, ["insert", "--workpiece", "plate", "--hole", "p3", "--position-error-mm", "2",
                                   "--axis-error-deg", "0.5", "--pattern", "spiral", "--seed", "4", "--json", str(out),
                                   "--out", str(tmp_path / "run")])
    assert res.exit_code == 0, res.output
    assert "inserted" in res.output and "search" in res.output
    rep = json.loads(out.read_text())
    assert rep["schema"] == "peghole.report/1" and rep["cell"] == "insert" and rep["success"] is True
    (h,) = rep["holes"]
    assert h["name"] == "p3" and h["inserted"] is True and h["failure_reason"] is None
    assert 9.6 <= h["extra"]["depth_mm"] <= 12.1 and 0.0 < h["search_s"] < 10.0 and h["extra"]["peak_force_n"] > 1.0
    r = rep["detail"]  # the insert cell's own report
    assert {"success", "search_s", "depth_mm", "peak_force_n", "failure_reason"} <= set(r)


class SlippingRobot(KinematicRobot):
    """The ideal arm on a loaded real-time loop: every ``every``-th period the loop misses
    ``missed`` robot ticks (the robot's clock jumps), as franky reports on a busy robot PC."""

    def __init__(self, *a, every: int = 5, missed: int = 3, **kw) -> None:
        super().__init__(*a, **kw)
        self.every, self.missed, self.n, self.dq_cmd_max = every, missed, 0, 0.0

    def command(self, q_d, dq_d=None) -> None:
        super().command(q_d, dq_d)
        if dq_d is not None:
            self.dq_cmd_max = max(self.dq_cmd_max, float(np.max(np.abs(dq_d))))

    def step(self) -> None:
        """The commanded motion spread over the periods that really passed (the arm moves on
        while the loop is late), its torque that of that motion: p changes by (τ − n(q, q̇)) h."""
        self.n += 1
        h = self.dt * (1 + (self.missed if self.n % self.every == 0 else 0))
        dq_new = (self.q_cmd - self.q) / h
        ddq = (dq_new - self.dq) / h
        self.q, self.dq, self.t = self.q_cmd.copy(), dq_new, self.t + h
        self.tau = self.model.mass_matrix(self.q) @ ddq + self.model.nonlinear_effects(self.q, self.dq)


def test_missed_ticks_slow_the_motion_instead_of_speeding_the_reference(fr3):
    """A loop that misses 3 of every 8 robot ticks: the skill's clock skips them (counted in
    ``periods_slipped``), so the approach's reference speed stays what it is on a punctual loop
    and the skill ends as it does there (no contact, retracted) instead of chasing a trajectory
    that ran ahead of q_r (joint speeds far above the FR3's); the observer integrates over the
    time that passed, so the arm's momentum in the missed ticks is no phantom force."""
    cfg = SkillConfig()
    runs = {}
    for missed in (0, 3):
        robot = SlippingRobot(fr3, _start_above(fr3, CENTER, AXIS), every=5, missed=missed)
        res = InsertionSkill(robot, fr3, CENTER, AXIS, cfg).run()
        runs[missed] = (res, robot)
    (r0, rob0), (r3, rob3) = runs[0], runs[3]
    assert r0.periods_slipped == 0
    assert r3.periods_slipped == pytest.approx(3 * rob3.n / 5, abs=4)
    assert [p.phase for p in r3.timeline] == [p.phase for p in r0.timeline] == ["approach", "contact", "retract"]
    assert r3.failure_reason.startswith("no_contact") and r3.retracted
    assert rob3.dq_cmd_max < 1.05 * rob0.dq_cmd_max
    assert abs(rob3.n - rob0.n) < 0.02 * rob0.n  # the same number of iterations: the same motion
    print(f"\npeak |f| punctual {r0.peak_force_N:.3f} N, missing ticks {r3.peak_force_N:.3f} N")
    assert r3.peak_force_N < r0.peak_force_N + 0.5
