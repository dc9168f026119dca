"""The simulated workcell: scene geometry (hole modules, peg, heightfield), the robot interface
(τ_J, gravity compensation, joint impedance), and the contact settings re-checked on the arm."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from peghole import spatial
from peghole.cad.builtin import panel, plate
from peghole.control.clik import AlignmentTask, PositionTask, PostureTask, solve_clik
from peghole.errors import ConfigError, PegholeError, RobotError
from peghole.robots import Q_HOME, FR3Model
from peghole.sim.modules import HoleModuleGeometry, PegGeometry
from peghole.sim.workcell import GraspConfig, Workcell, WorkcellConfig


@pytest.fixture(scope="module")
def plate_cell():
    cell = Workcell(plate(), "p2", WorkcellConfig(), np.random.default_rng(0))
    cell.reset(Q_HOME)
    return cell


def _ray(cell, origin, direction) -> tuple[float, str]:
    """Distance along the ray to the first part geom (group 0) and its name."""
    gid = np.zeros(1, dtype=np.int32)
    d = mujoco.mj_ray(cell.model, cell.data, np.asarray(origin, float), np.asarray(direction, float),
                      np.array([1, 0, 0, 0, 0, 0], dtype=np.uint8), 1, -1, gid)
    return float(d), cell.model.geom(gid[0]).name if gid[0] >= 0 else ""


def _ik(model: FR3Model, p: np.ndarray, axis_in: np.ndarray) -> np.ndarray:
    q = Q_HOME.copy()
    for _ in range(800):
        q = q + 0.005 * solve_clik(model, q, [AlignmentTask(axis_in, 20.0), PositionTask(p, gain=np.full(3, 20.0))],
                                   0.005, posture=PostureTask(Q_HOME))
    return q


def test_hole_module_bore_and_entry_face_at_the_true_pose(plate_cell):
    cell = plate_cell
    T = cell.T_base_hole
    R = 0.5 * cell.hole.diameter
    # the entry face (the patch and the ring tops) is the hole frame's z = 0 plane
    for x, y in [(0.008, 0.0), (0.0, -0.015), (0.012, 0.012), (-0.006, 0.003)]:  # within the footprint
        p = spatial.apply(T, np.array([[x, y, 0.05]]))[0]
        dist, name = _ray(cell, p, -T[:3, 2])
        assert dist == pytest.approx(0.05, abs=1e-7), (x, y, name)
        assert name.startswith("hole_p2")
    # the bore: from the axis, 2 mm down, the wall lies between R and the polygon's corner radius
    geo = cell.module
    hits = []
    for th in np.linspace(0, 2 * np.pi, 97)[:-1]:
        p = spatial.apply(T, np.array([[0.0, 0.0, -0.002]]))[0]
        dist, _ = _ray(cell, p, spatial.rotate(T, np.array([np.cos(th), np.sin(th), 0.0])))
        hits.append(dist)
    hits = np.array(hits)
    print(f"\nbore radius: {hits.min() * 1e3:.4f} … {hits.max() * 1e3:.4f} mm (nominal {R * 1e3:.3f} mm, "
          f"{geo.n_segments} boxes)")
    assert hits.min() >= R - 1e-7 and hits.max() <= geo.bore_radius_max() + 1e-7
    assert geo.bore_radius_max() - R < 0.03e-3
    # nothing in the bore down to the module depth: a ray down the axis passes the module
    dist, name = _ray(cell, spatial.apply(T, np.array([[0.0, 0.0, 0.01]]))[0], -T[:3, 2])
    assert dist > 0.01 + geo.depth and not name.startswith("hole_p2")


@pytest.mark.slow
def test_sloped_hole_module_on_the_panel_and_heightfield_around_it():
    wp = panel()
    cell = Workcell(wp, "h3", WorkcellConfig(), np.random.default_rng(1))
    cell.reset(Q_HOME)
    T = cell.T_base_hole
    tilt = np.degrees(np.arccos(T[2, 2]))
    assert 17.0 < tilt < 21.0  # h3 lies on the ramp, ~19° off vertical
    dist, name = _ray(cell, spatial.apply(T, np.array([[0.012, 0.004, 0.03]]))[0], -T[:3, 2])
    assert dist == pytest.approx(0.03, abs=1e-7) and name.startswith("hole_h3")
    # far from the holes, the heightfield follows the panel's top surface (2 mm cells)
    from peghole.cad.builtin import panel_height

    for x, y in [(-0.15, 0.10), (0.0, 0.0), (0.17, 0.1)]:
        p = spatial.apply(cell.T_base_part, np.array([[x, y, 0.3]]))[0]
        dist, name = _ray(cell, p, np.array([0.0, 0.0, -1.0]))
        z_part = 0.3 - dist + 0.0  # part frame z: the part is not rotated (yaw 0)
        assert name == "part_surface"
        assert z_part == pytest.approx(float(panel_height(np.array(x), np.array(y))), abs=0.5e-3)


def test_peg_tip_site_matches_the_model_with_the_true_grasp():
    cfg = WorkcellConfig(grasp=GraspConfig(offset_m=0.001, tilt_deg=1.0))
    cell = Workcell(plate(), "p1", cfg, np.random.default_rng(3))
    q = Q_HOME + np.array([0.1, -0.2, 0.05, 0.3, -0.1, 0.2, 0.4])
    cell.reset(q)
    true_model = FR3Model(T_flange_tool=cell.T_flange_tip_true)
    # the MJCF gives the hand its -45° as a 7-digit quaternion: 3e-8 rad from the URDF's
    np.testing.assert_allclose(cell.true_tip_pose(), true_model.fk(q), atol=1e-7)
    err_m, err_rad = spatial.pose_error(cell.T_flange_tip_nominal, cell.T_flange_tip_true)
    assert err_m == pytest.approx(0.001, abs=1e-9)
    assert np.degrees(err_rad) == pytest.approx(1.0, abs=1e-6)
    assert cell.scene.peg.radius == pytest.approx(0.5 * (0.008 - 0.0005))


def test_tau_J_closes_the_momentum_balance_even_when_the_wrist_saturates(plate_cell):
    """What the joint torque sensors report is exactly the torque that moved the arm: M Δq̇/dt =
    τ_J − (C q̇ + g) + τ_contact, including MuJoCo's implicit damping and clamped actuators."""
    cfg = WorkcellConfig()
    cfg.torque_sensor.noise_Nm = 0.0
    cfg.torque_sensor.bias_Nm = 0.0
    cell = Workcell(plate(), "p2", cfg)
    cell.reset(Q_HOME)
    m, d = cell.model, cell.data
    M = np.zeros((m.nv, m.nv))
    worst, saturated = 0.0, False
    for k in range(80):
        cell.command(Q_HOME + (0.05 if k >= 5 else 0.0))  # a step: the wrist hits its 12 N·m limit
        v0 = d.qvel.copy()
        cell.step()
        mujoco.mj_fullM(m, d, M)
        lhs = M @ (d.qvel - v0) / m.opt.timestep
        rhs = cell.state().tau_J - d.qfrc_bias
        worst = max(worst, float(np.abs(lhs - rhs).max()))
        saturated |= bool(np.any(np.abs(d.qfrc_actuator[4:7]) >= 12.0 - 1e-9))
    assert saturated
    assert worst < 1e-9


def test_sensor_noise_and_bias(plate_cell):
    cfg = WorkcellConfig()
    cell = Workcell(plate(), "p2", cfg, np.random.default_rng(7))
    cell.reset(Q_HOME)
    samples = np.array([cell.state().tau_J for _ in range(2000)])
    std = samples.std(axis=0)
    assert np.allclose(std, cfg.torque_sensor.noise_Nm, rtol=0.1)
    assert np.all(np.abs(cell._tau_bias) <= cfg.torque_sensor.bias_Nm) and np.abs(cell._tau_bias).max() > 0.0


def test_gravity_is_compensated_by_the_robot(plate_cell):
    cell = Workcell(plate(), "p2", WorkcellConfig())
    q = Q_HOME + np.array([0.3, 0.4, -0.2, 0.5, 0.2, -0.3, 0.1])
    cell.reset(q)
    for _ in range(500):
        cell.command(q)
        cell.step()
    drift = np.abs(cell.state().q - q).max()
    assert drift < 2e-4  # holding still at the commanded pose (stiffness 2000-3000 N·m/rad, friction 20 %)


def test_contact_settings_on_the_full_arm_press_and_slide():
    """DESIGN.md's settings re-checked with the arm: the held peg pressed 1 mm into the patch
    (through the joint impedance) and slid 10 mm at 10 mm/s keeps contact at every step, with
    micrometre penetration and a steady force (solimp dmin = 0: with 0.95 it hops)."""
    cell = Workcell(plate(), "p2", WorkcellConfig(), np.random.default_rng(0))
    model = FR3Model(T_flange_tool=cell.T_flange_tip_true)
    T = cell.T_base_hole
    n = -T[:3, 2]
    p0 = spatial.apply(T, np.array([[0.015, -0.005, 0.002]]))[0]
    q0 = _ik(model, p0, n)
    cell.reset(q0)
    q, on, force, depth = q0.copy(), [], [], []
    ey = T[:3, 1]
    for k in range(1700):
        t = k * 1e-3
        p = p0 + n * (min(t / 0.4, 1.0) * 0.003) + ey * (max(t - 0.6, 0.0) * 0.01)
        q = q + 1e-3 * solve_clik(model, q, [PositionTask(p), AlignmentTask(n)], 1e-3, posture=PostureTask(q0))
        cell.command(q)
        cell.step()
        if t > 0.7:
            on.append(cell.data.ncon > 0)
            force.append(cell.contact_force())
            depth.append(cell.hole_depth())
    force, depth = np.array(force), np.array(depth)
    print(f"\npress + slide: contact {np.mean(on):.3f} of steps, force {force.mean():.2f} ± {force.std():.2f} N, "
          f"tip depth {depth.mean() * 1e3:.4f} mm (max {depth.max() * 1e3:.4f})")
    assert np.all(on)
    assert 2.0 < force.mean() < 40.0 and force.std() < 0.1 * force.mean()
    assert depth.max() < 0.05e-3


def test_peg_fits_with_0p2_mm_clearance_and_release_leaves_it():
    cfg = WorkcellConfig(clearance_m=0.0002)
    cell = Workcell(plate(), "p3", cfg, np.random.default_rng(0))
    model = FR3Model(T_flange_tool=cell.T_flange_tip_true)
    T = cell.T_base_hole
    q = _ik(model, spatial.apply(T, np.array([[0.0, 0.0, -0.006]]))[0], -T[:3, 2])  # 6 mm in, coaxial
    cell.reset(q)  # refuses a start in contact: the 11.8 mm peg sits in the 12 mm bore untouched
    assert cell.hole_depth() == pytest.approx(0.006, abs=2e-5)
    assert cell.lateral_offset() < 2e-5
    cell.release()
    assert cell.released and cell.released_depth == pytest.approx(0.006, abs=2e-5)
    assert cell.model.geom_contype[cell._peg_geoms].sum() == 0


def test_estimated_hole_errors_are_exact(plate_cell):
    rng = np.random.default_rng(11)
    for _ in range(5):
        est = plate_cell.estimated_hole(0.004, 1.5, rng)
        T = plate_cell.T_base_hole
        d = est.center - T[:3, 3]
        assert np.linalg.norm(d) == pytest.approx(0.004)
        assert abs(d @ T[:3, 2]) < 1e-12  # in the entry plane
        assert np.degrees(spatial.angle_between(est.axis, T[:3, 2])) == pytest.approx(1.5)


def test_bad_inputs_name_the_fix():
    with pytest.raises(ValueError, match="millimetres"):
        WorkcellConfig(clearance_m=0.004)
    with pytest.raises(PegholeError, match="no hole"):
        Workcell(plate(), "h9")
    with pytest.raises(ConfigError, match="24"):
        HoleModuleGeometry(radius=0.005, depth=0.01, n_segments=16)
    with pytest.raises(ConfigError, match="metres"):
        PegGeometry(radius=4.75)
    cell = Workcell(plate(), "p2")
    with pytest.raises(RobotError, match="7"):
        cell.reset(np.zeros(9))
    with pytest.raises(RobotError, match="finite"):
        cell.command(np.full(7, np.nan))
