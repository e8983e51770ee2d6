"""UR5e kinematics: reference poses, FK∘IK identity, reachability, frames."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from ka.cellconfig import SIM_CELL, Plate
from run import kinematics as kin

# Analytic IK is exact up to float round-off through ~20 matrix products.
IK_TOL_RAD = 1e-8
POS_TOL_M = 1e-9


def test_zero_pose_matches_the_ur5e_reference():
    # At q = 0 the UR5e flange lies at x = a2 + a3, y = -(d4 + d6), z = d1 - d5 (UR DH page).
    T = kin.forward_kinematics(np.zeros(6))
    np.testing.assert_allclose(T[:3, 3], [-0.425 - 0.3922, -(0.1333 + 0.0996), 0.1625 - 0.0997], atol=POS_TOL_M)
    # ... pointing along -y of the base with the flange z axis.
    np.testing.assert_allclose(T[:3, 2], [0.0, -1.0, 0.0], atol=1e-12)


def test_rotation_vectors_round_trip_including_half_turns():
    rng = np.random.default_rng(1)
    axes = rng.normal(size=(500, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0, np.pi, 497), [0.0, 1e-9, np.pi]])
    rv = axes * angles[:, None]
    back = kin.matrix_to_rotvec(kin.rotvec_to_matrix(rv))
    same = np.minimum(np.linalg.norm(back - rv, axis=1), np.linalg.norm(back + rv, axis=1))  # pi: +-axis
    assert np.max(same) < 1e-9


def test_fk_of_every_ik_solution_reproduces_random_poses():
    rng = np.random.default_rng(0)
    q = rng.uniform(-np.pi, np.pi, (500, 6))
    T = kin.forward_kinematics(q)
    q_all, valid = kin.inverse_kinematics_all(T)
    assert valid.any(axis=1).all()
    T_back = kin.forward_kinematics(q_all)
    err = np.linalg.norm(T_back[..., :3, 3] - T[:, None, :3, 3], axis=-1)
    assert np.max(np.where(valid, err, 0.0)) < 1e-9
    # The solution nearest the generating joints is those joints.
    q_near, found = kin.nearest_solution(q_all, valid, q)
    assert found.all()
    assert np.max(np.abs(q_near - q)) < IK_TOL_RAD


def test_home_pose_inverts_to_the_home_joints_with_the_tcp():
    home = np.asarray(SIM_CELL.robot.home_joints_rad)
    tcp = np.asarray(SIM_CELL.robot.tcp_offset_m_rad)
    q, found = kin.inverse_kinematics(kin.forward_kinematics(home, tcp), home, tcp)
    assert found
    np.testing.assert_allclose(q, home, atol=IK_TOL_RAD)


def test_unreachable_poses_are_flagged():
    T = kin.pose_to_matrix(np.array([[2.0, 0.0, 0.3, np.pi, 0, 0], [0.0, 0.0, 1.5, np.pi, 0, 0]]))
    q, found = kin.inverse_kinematics(T, np.zeros(6))
    assert not found.any() and np.isnan(q).all()
    ok, q_path = kin.reachable(np.array([0.0, 1500.0, 0.0]), np.zeros(3), np.full(3, 15.0), SIM_CELL)
    assert ok.tolist() == [True, False, True]
    assert np.isnan(q_path[1]).all()


def test_reachable_nozzle_points_are_where_fk_puts_the_nozzle_and_it_points_down():
    x = np.linspace(-100, 100, 50)
    y = np.linspace(50, -50, 50)
    z = np.full(50, 15.0)
    ok, q = kin.reachable(x, y, z, SIM_CELL)
    assert ok.all()
    T = kin.forward_kinematics(q, np.asarray(SIM_CELL.robot.tcp_offset_m_rad))
    p_mm = kin.base_to_plate_mm(T[:, :3, 3], SIM_CELL.plate)
    np.testing.assert_allclose(p_mm, np.stack([x, y, z], -1), atol=1e-6)
    np.testing.assert_allclose(T[:, :3, 2], np.tile([0.0, 0.0, -1.0], (50, 1)), atol=1e-9)
    # One arm configuration along the path: neighbouring joint sets are close.
    assert np.max(np.abs(np.diff(q, axis=0))) < 0.1


def test_reachable_is_fast_on_a_2000_sample_plan():
    t = np.linspace(0, 2 * np.pi, 2000)
    x, y, z = 100 * np.cos(t), 100 * np.sin(t), np.full(2000, 15.0)
    kin.reachable(x[:10], y[:10], z[:10], SIM_CELL)  # warm-up
    start = time.perf_counter()
    ok, _ = kin.reachable(x, y, z, SIM_CELL)
    elapsed = time.perf_counter() - start
    assert ok.all()
    assert elapsed < 0.5, f"reachable() took {elapsed:.3f} s for 2000 samples"


def test_plate_frame_round_trip_and_yaw():
    plate = dataclasses.replace(Plate(), origin_m=(0.4, 0.1, 0.02), yaw_deg=90.0)
    p = kin.plate_to_base_m(np.array([100.0]), np.array([0.0]), np.array([15.0]), plate)
    np.testing.assert_allclose(p[0], [0.4, 0.2, 0.035], atol=1e-12)  # plate x = base y at 90 deg
    pts = np.random.default_rng(2).uniform(-100, 100, (20, 3))
    back = kin.base_to_plate_mm(kin.plate_to_base_m(pts[:, 0], pts[:, 1], pts[:, 2], plate), plate)
    np.testing.assert_allclose(back, pts, atol=1e-9)


def test_joint_axis_of_the_last_joint_is_the_flange_z_axis():
    q = np.array([0.3, -1.2, 1.4, -1.7, -1.5, 0.8])
    axis, point = kin.joint_axis_base(q, 5)
    T = kin.forward_kinematics(q)
    np.testing.assert_allclose(axis, T[:3, 2], atol=1e-12)
    # The flange origin lies on the axis.
    offset = T[:3, 3] - point
    np.testing.assert_allclose(np.cross(offset, axis), 0.0, atol=1e-12)


@pytest.mark.parametrize("joint", range(6))
def test_rotating_a_joint_rotates_the_flange_about_its_axis(joint):
    q = np.array([0.3, -1.2, 1.4, -1.7, -1.5, 0.8])
    axis, point = kin.joint_axis_base(q, joint)
    dq = np.zeros(6)
    dq[joint] = 0.4
    p0 = kin.forward_kinematics(q)[:3, 3]
    p1 = kin.forward_kinematics(q + dq)[:3, 3]
    # Rodrigues rotation of p0 about the axis line by 0.4 rad.
    R = kin.rotvec_to_matrix(axis * 0.4)
    np.testing.assert_allclose(p1, point + R @ (p0 - point), atol=1e-12)
