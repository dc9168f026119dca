"""Multiway reconstruction (seed 000 sec. 3.1, eq. 2-7).

Pairwise point-to-plane ICP (``registration.icp_point_to_plane_o3d``, eq. 3-5) started from the robot's camera poses (odometry edges i -> i+1 and
loop closures i -> i+k), a pose graph optimised with a line process (Open3D's implementation of
Choi et al., the seed's ref. [27]), then the optimised graph re-anchored to *all* n robot poses
(not only view 0), and the views merged (eq. 7) and voxel-downsampled.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from peghole import spatial
from peghole.config import ReconstructConfig
from peghole.errors import RegistrationError
from peghole.perception.registration import estimate_normals, icp_point_to_plane_o3d, kabsch


@dataclass
class Reconstruction:
    cloud: object  # open3d.geometry.PointCloud, base frame (no normals)
    T_base_cam: list[np.ndarray]  # refined camera poses
    edges: list[tuple[int, int, float, float]]  # (source, target, fitness, inlier rmse)


def fit_poses_rigidly(T_src: list[np.ndarray], T_dst: list[np.ndarray], depth: float = 0.5) -> np.ndarray:
    """The rigid T (dst <- src frame) that best maps the cameras T_src onto T_dst: a Kabsch fit
    of points on a square at working distance in front of every camera, so the fit weights the
    poses as the scene sees them."""
    probe = np.array([[0, 0, 0], [0, 0, depth], [0.15, 0, depth], [0, 0.15, depth], [-0.15, 0, depth], [0, -0.15, depth]])
    A = np.vstack([spatial.apply(T, probe) for T in T_src])
    B = np.vstack([spatial.apply(T, probe) for T in T_dst])
    return kabsch(A, B)


def reconstruct(clouds_cam: list, T_base_cam_robot: list[np.ndarray], cfg: ReconstructConfig) -> Reconstruction:
    """Align the per-view clouds (camera frames) and merge them in the base frame."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    n = len(clouds_cam)
    if n == 0:
        raise RegistrationError("no views to reconstruct")
    full = clouds_cam
    clouds_cam = []
    for pcd in full:  # register at a coarser resolution than the merge; normals towards the camera
        down = pcd.voxel_down_sample(cfg.voxel_m)
        estimate_normals(down, cfg.normal_radius_m, cfg.normal_max_nn, np.zeros(3))
        clouds_cam.append(down)
    graph = reg.PoseGraph()
    for T in T_base_cam_robot:  # nodes map camera -> base, initialised at the robot's poses
        graph.nodes.append(reg.PoseGraphNode(np.asarray(T)))
    edges = []
    fine = cfg.icp_max_corr_m[-1]
    icp_scale = 1.0 / cfg.icp_noise_m**2  # Open3D's information assumes unit noise per correspondence
    for i in range(n):
        for k in range(1, cfg.loop_closure_gap + 1):
            j = i + k
            if j >= n:
                break
            # ICP of view j (source) onto view i (target), from the robot's relative pose.
            T_init = spatial.invert(T_base_cam_robot[i]) @ T_base_cam_robot[j]
            res = icp_point_to_plane_o3d(clouds_cam[j], clouds_cam[i], T_init, cfg.icp_max_corr_m, cfg.icp_iterations)
            odometry = k == 1
            if not odometry and res.fitness < cfg.min_overlap:
                continue
            if odometry and res.fitness < 0.1:
                raise RegistrationError(f"views {i} and {j} do not overlap (ICP fitness {res.fitness:.2f}); "
                                        "plan the scan with more overlap between consecutive views")
            info = reg.get_information_matrix_from_point_clouds(clouds_cam[j], clouds_cam[i], fine, res.transformation)
            graph.edges.append(reg.PoseGraphEdge(j, i, res.transformation, info * icp_scale, uncertain=not odometry))
            edges.append((j, i, float(res.fitness), float(res.inlier_rmse)))
    reference = 0
    if cfg.anchor == "robot_prior":
        # A world node tied to every view by the robot's pose and its accuracy: the optimiser
        # fuses the ICP edges with the robot's poses, so neither view 0's error nor ICP's sliding
        # along a smooth surface (weak directions of its information matrix) is inherited.
        graph.nodes.append(reg.PoseGraphNode(np.eye(4)))
        reference = n
        info_robot = np.diag([1.0 / np.radians(cfg.robot_sigma_deg) ** 2] * 3 + [1.0 / cfg.robot_sigma_m**2] * 3)
        for i, T in enumerate(T_base_cam_robot):
            graph.edges.append(reg.PoseGraphEdge(i, n, np.asarray(T), info_robot, uncertain=False))
    # Global optimisation with line process (eq. 6 + [27]).
    option = reg.GlobalOptimizationOption(max_correspondence_distance=fine,
                                          edge_prune_threshold=cfg.edge_prune_threshold,
                                          preference_loop_closure=1.0, reference_node=reference)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                                reg.GlobalOptimizationConvergenceCriteria(), option)
    T_opt = [np.asarray(graph.nodes[i].pose) for i in range(n)]
    if cfg.anchor == "fit":
        # Re-anchor the graph (fixed on view 0) rigidly to all n robot poses.
        T_fix = fit_poses_rigidly(T_opt, T_base_cam_robot)
        T_opt = [T_fix @ T for T in T_opt]
    merged = o3d.geometry.PointCloud()
    for pcd, T in zip(full, T_opt):
        merged += o3d.geometry.PointCloud(pcd).transform(T)
    merged = merged.voxel_down_sample(cfg.merge_voxel_m)
    return Reconstruction(merged, T_opt, edges)
