"""UR5e kinematics, vectorised in numpy: forward and analytic inverse kinematics, the
plate frame ↔ robot base frame, and the nozzle pose for drawing.

DH parameters of the UR5e from Universal Robots, "DH parameters for calculations of
kinematics and dynamics" (universal-robots.com/articles/ur/application-installation/
dh-parameters-for-calculations-of-kinematics-and-dynamics/): d1 = 0.1625, a2 = -0.425,
a3 = -0.3922, d4 = 0.1333, d5 = 0.0997, d6 = 0.0996 m, alpha = (pi/2, 0, 0, pi/2,
-pi/2, 0). The closed-form inverse follows K. P. Hawkins, "Analytic Inverse Kinematics
for the Universal Robots UR-5/UR-10 Arms" (Georgia Tech, 2013): up to 8 solutions
(shoulder left/right x wrist up/down x elbow up/down).

These are the nominal parameters; a real arm's factory calibration differs by up to a
few mm, so the real-cell runner asks the robot (``getInverseKinematics``) for the joint
targets it streams and uses this module for the fast whole-plan reachability check and
for cross-checks. Poses follow the UR convention ``[x, y, z, rx, ry, rz]`` (m, rotation
vector in rad).
"""

from __future__ import annotations

import numpy as np

from ka.cellconfig import CellConfig, Plate

# UR5e nominal DH parameters, m and rad (source in the module docstring).
D_M = np.array([0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996])
A_M = np.array([0.0, -0.425, -0.3922, 0.0, 0.0, 0.0])
ALPHA_RAD = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])
# The controller's joint range on a UR5e: +-360 degrees on every joint.
JOINT_LIMIT_RAD = 2.0 * np.pi
# An analytic solution counts when FK reproduces the pose this well; sin(theta5) below
# this is the wrist singularity, where theta6 is undetermined.
IK_TOL_M = 1e-6
WRIST_SINGULAR = 1e-6


# -- rotations -------------------------------------------------------------------------


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrices from rotation vectors (Rodrigues). [..., 3] -> [..., 3, 3]."""
    r = np.asarray(rotvec, dtype=float)
    theta = np.linalg.norm(r, axis=-1)[..., None, None]
    safe = np.where(theta > 1e-12, theta, 1.0)
    k = r / safe[..., 0]
    kx, ky, kz = k[..., 0], k[..., 1], k[..., 2]
    zero = np.zeros_like(kx)
    K = np.stack([np.stack([zero, -kz, ky], -1), np.stack([kz, zero, -kx], -1), np.stack([-ky, kx, zero], -1)], -2)
    eye = np.broadcast_to(np.eye(3), K.shape)
    R = eye + np.sin(theta) * K + (1.0 - np.cos(theta)) * (K @ K)
    return np.where(theta > 1e-12, R, eye)


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation vectors from rotation matrices, via the quaternion (Shepperd's method,
    stable at every angle). [..., 3, 3] -> [..., 3], angle in [0, pi]."""
    R = np.asarray(R, dtype=float)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    trace = m00 + m11 + m22
    # Four candidate quaternions (w, x, y, z); each is accurate where its pivot is largest.
    cands = np.stack(
        [
            np.stack(
                [1 + trace, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1
            ),
            np.stack(
                [
                    R[..., 2, 1] - R[..., 1, 2],
                    1 + m00 - m11 - m22,
                    R[..., 0, 1] + R[..., 1, 0],
                    R[..., 0, 2] + R[..., 2, 0],
                ],
                -1,
            ),
            np.stack(
                [
                    R[..., 0, 2] - R[..., 2, 0],
                    R[..., 0, 1] + R[..., 1, 0],
                    1 - m00 + m11 - m22,
                    R[..., 1, 2] + R[..., 2, 1],
                ],
                -1,
            ),
            np.stack(
                [
                    R[..., 1, 0] - R[..., 0, 1],
                    R[..., 0, 2] + R[..., 2, 0],
                    R[..., 1, 2] + R[..., 2, 1],
                    1 - m00 - m11 + m22,
                ],
                -1,
            ),
        ],
        -2,
    )
    pivot = np.argmax(np.stack([trace, m00, m11, m22], -1), axis=-1)
    quat = np.take_along_axis(cands, pivot[..., None, None], axis=-2)[..., 0, :]
    quat = quat / np.linalg.norm(quat, axis=-1, keepdims=True)
    quat = quat * np.where(quat[..., :1] < 0, -1.0, 1.0)  # w >= 0: angle <= pi
    v = quat[..., 1:]
    sin_half = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(sin_half, quat[..., :1])
    return np.where(sin_half > 1e-12, v * angle / np.where(sin_half > 1e-12, sin_half, 1.0), 2.0 * v)


def pose_to_matrix(pose: np.ndarray) -> np.ndarray:
    """Homogeneous transforms from UR poses [x, y, z, rx, ry, rz]. [..., 6] -> [..., 4, 4]."""
    pose = np.asarray(pose, dtype=float)
    T = np.zeros(pose.shape[:-1] + (4, 4))
    T[..., :3, :3] = rotvec_to_matrix(pose[..., 3:])
    T[..., :3, 3] = pose[..., :3]
    T[..., 3, 3] = 1.0
    return T


def matrix_to_pose(T: np.ndarray) -> np.ndarray:
    """UR poses from homogeneous transforms. [..., 4, 4] -> [..., 6]."""
    T = np.asarray(T, dtype=float)
    return np.concatenate([T[..., :3, 3], matrix_to_rotvec(T[..., :3, :3])], -1)


def _rot_z(angle_rad: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


# -- forward kinematics ----------------------------------------------------------------


def _dh(theta: np.ndarray, i: int) -> np.ndarray:
    """DH link transform of joint ``i`` at angles ``theta`` [...] -> [..., 4, 4]."""
    c, s = np.cos(theta), np.sin(theta)
    ca, sa = np.cos(ALPHA_RAD[i]), np.sin(ALPHA_RAD[i])
    T = np.zeros(np.shape(theta) + (4, 4))
    T[..., 0, 0], T[..., 0, 1], T[..., 0, 2], T[..., 0, 3] = c, -s * ca, s * sa, A_M[i] * c
    T[..., 1, 0], T[..., 1, 1], T[..., 1, 2], T[..., 1, 3] = s, c * ca, -c * sa, A_M[i] * s
    T[..., 2, 1], T[..., 2, 2], T[..., 2, 3] = sa, ca, D_M[i]
    T[..., 3, 3] = 1.0
    return T


def joint_frames(q_rad: np.ndarray) -> np.ndarray:
    """Frames 0..6 in the base frame (frame i-1's z axis is joint i's axis; frame 6 is
    the flange). [..., 6] -> [..., 7, 4, 4]."""
    q = np.asarray(q_rad, dtype=float)
    frames = [np.broadcast_to(np.eye(4), q.shape[:-1] + (4, 4))]
    for i in range(6):
        frames.append(frames[-1] @ _dh(q[..., i], i))
    return np.stack(frames, -3)


def forward_kinematics(q_rad: np.ndarray, tcp_offset_m_rad: np.ndarray | None = None) -> np.ndarray:
    """Flange (or TCP, with ``tcp_offset_m_rad`` [6]) pose in the base frame.
    [..., 6] joint angles, rad -> [..., 4, 4]."""
    q = np.asarray(q_rad, dtype=float)
    T = np.broadcast_to(np.eye(4), q.shape[:-1] + (4, 4))
    for i in range(6):
        T = T @ _dh(q[..., i], i)
    if tcp_offset_m_rad is not None:
        T = T @ pose_to_matrix(np.asarray(tcp_offset_m_rad, dtype=float))
    return T


def joint_axis_base(q_rad: np.ndarray, joint: int) -> tuple[np.ndarray, np.ndarray]:
    """Joint ``joint``'s rotation axis in the base frame: (unit direction [..., 3], a point
    on it [..., 3], m)."""
    frames = joint_frames(q_rad)
    return frames[..., joint, :3, 2], frames[..., joint, :3, 3]


# -- inverse kinematics ----------------------------------------------------------------


def _wrap(angle_rad: np.ndarray) -> np.ndarray:
    return (angle_rad + np.pi) % (2.0 * np.pi) - np.pi


def inverse_kinematics_all(T_flange: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All 8 analytic solutions for flange poses (Hawkins 2013).

    Args:
      T_flange: flange poses in the base frame. Shape [..., 4, 4].
    Returns:
      (q_rad [..., 8, 6] in (-pi, pi], valid [..., 8]): ``valid`` is False where a branch
      has no real solution (out of reach), at the wrist singularity, or where FK does not
      reproduce the pose within ``IK_TOL_M``.
    """
    T = np.asarray(T_flange, dtype=float)
    d4, d6 = D_M[3], D_M[5]
    a2, a3 = A_M[1], A_M[2]
    shape = T.shape[:-2]
    R, p = T[..., :3, :3], T[..., :3, 3]
    p05 = p - d6 * R[..., :, 2]  # wrist centre (frame 5 origin)
    r_xy = np.hypot(p05[..., 0], p05[..., 1])
    ok1 = r_xy >= d4
    psi = np.arctan2(p05[..., 1], p05[..., 0])
    phi = np.arccos(np.clip(d4 / np.maximum(r_xy, 1e-12), -1.0, 1.0))
    sols, valid = [], []
    for s1 in (1.0, -1.0):
        t1 = psi + s1 * phi + np.pi / 2
        c1, sn1 = np.cos(t1), np.sin(t1)
        arg5 = (p[..., 0] * sn1 - p[..., 1] * c1 - d4) / d6
        ok5 = ok1 & (np.abs(arg5) <= 1.0 + 1e-9)
        acos5 = np.arccos(np.clip(arg5, -1.0, 1.0))
        for s5 in (1.0, -1.0):
            t5 = s5 * acos5
            sin5 = np.sin(t5)
            ok_wrist = ok5 & (np.abs(sin5) > WRIST_SINGULAR)
            safe5 = np.where(np.abs(sin5) > WRIST_SINGULAR, sin5, 1.0)
            # theta6 from the base x/y axes seen in the flange frame (rows of R).
            t6 = np.arctan2(
                (-R[..., 0, 1] * sn1 + R[..., 1, 1] * c1) / safe5, (R[..., 0, 0] * sn1 - R[..., 1, 0] * c1) / safe5
            )
            T01 = _dh(t1, 0)
            T45 = _dh(t5, 4)
            T56 = _dh(t6, 5)
            T14 = np.linalg.inv(T01) @ T @ np.linalg.inv(T45 @ T56)
            p13 = T14[..., :3, 3] - d4 * T14[..., :3, 1]  # frame 3 origin in frame 1
            r13 = np.linalg.norm(p13[..., :2], axis=-1)
            arg3 = (r13**2 - a2**2 - a3**2) / (2.0 * a2 * a3)
            ok3 = ok_wrist & (np.abs(arg3) <= 1.0 + 1e-9)
            acos3 = np.arccos(np.clip(arg3, -1.0, 1.0))
            for s3 in (1.0, -1.0):
                t3 = s3 * acos3
                t2 = -np.arctan2(p13[..., 1], -p13[..., 0]) + np.arcsin(
                    np.clip(a3 * np.sin(t3) / np.maximum(r13, 1e-12), -1.0, 1.0)
                )
                T13 = _dh(t2, 1) @ _dh(t3, 2)
                T34 = np.linalg.inv(T13) @ T14
                t4 = np.arctan2(T34[..., 1, 0], T34[..., 0, 0])
                q = np.stack([t1, t2, t3, t4, t5, t6], -1)
                sols.append(_wrap(q))
                valid.append(ok3)
    q_all = np.stack(sols, -2)
    ok = np.stack(valid, -1)
    # Keep only solutions FK confirms (the clipped branches near the reach limit).
    T_check = forward_kinematics(q_all)
    err = np.linalg.norm(T_check[..., :3, 3] - p[..., None, :], axis=-1)
    rot_err = np.linalg.norm(T_check[..., :3, :3] - R[..., None, :, :], axis=(-2, -1))
    ok = ok & (err < IK_TOL_M) & (rot_err < 1e-5)
    assert q_all.shape == shape + (8, 6)
    return q_all, ok


def nearest_solution(q_all: np.ndarray, valid: np.ndarray, q_near_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The valid solution closest to ``q_near_rad`` (each joint shifted by 2*pi multiples
    towards it, within the +-2*pi joint range).

    Args:
      q_all, valid: from :func:`inverse_kinematics_all`. Shapes [..., 8, 6], [..., 8].
      q_near_rad: reference joints, [6] or [..., 6].
    Returns:
      (q_rad [..., 6], found [...]); q is NaN where no solution exists.
    """
    near = np.asarray(q_near_rad, dtype=float)[..., None, :]
    q = near + _wrap(q_all - near)
    q = np.where(np.abs(q) > JOINT_LIMIT_RAD, q - np.sign(q) * 2.0 * np.pi, q)
    dist = np.where(valid, np.max(np.abs(q - near), axis=-1), np.inf)
    best = np.argmin(dist, axis=-1)
    q_best = np.take_along_axis(q, best[..., None, None], axis=-2)[..., 0, :]
    found = np.isfinite(np.take_along_axis(dist, best[..., None], -1)[..., 0])
    return np.where(found[..., None], q_best, np.nan), found


def inverse_kinematics(
    T_tcp: np.ndarray, q_near_rad: np.ndarray, tcp_offset_m_rad: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Joint angles reaching TCP poses, the solution nearest ``q_near_rad``.

    Args:
      T_tcp: TCP poses in the base frame. Shape [..., 4, 4].
      q_near_rad: reference joints, rad. Shape [6] or [..., 6].
      tcp_offset_m_rad: TCP in the flange frame, [6]; None for the flange itself.
    Returns:
      (q_rad [..., 6] (NaN where unreachable), found [...]).
    """
    T = np.asarray(T_tcp, dtype=float)
    if tcp_offset_m_rad is not None:
        T = T @ np.linalg.inv(pose_to_matrix(np.asarray(tcp_offset_m_rad, dtype=float)))
    return nearest_solution(*inverse_kinematics_all(T), q_near_rad)


# -- plate frame and the nozzle --------------------------------------------------------


def plate_to_base_m(x_mm: np.ndarray, y_mm: np.ndarray, z_mm: np.ndarray, plate: Plate) -> np.ndarray:
    """Plate-frame points (mm) in the robot base frame (m). Shapes [...] -> [..., 3]."""
    x, y, z = (np.asarray(a, dtype=float) / 1000.0 for a in (x_mm, y_mm, z_mm))
    yaw = np.deg2rad(plate.yaw_deg)
    c, s = np.cos(yaw), np.sin(yaw)
    o = np.asarray(plate.origin_m, dtype=float)
    return np.stack([o[0] + c * x - s * y, o[1] + s * x + c * y, o[2] + z], -1)


def base_to_plate_mm(p_base_m: np.ndarray, plate: Plate) -> np.ndarray:
    """Base-frame points (m) in the plate frame (mm). [..., 3] -> [..., 3]."""
    p = np.asarray(p_base_m, dtype=float) - np.asarray(plate.origin_m, dtype=float)
    yaw = np.deg2rad(plate.yaw_deg)
    c, s = np.cos(yaw), np.sin(yaw)
    return 1000.0 * np.stack([c * p[..., 0] + s * p[..., 1], -s * p[..., 0] + c * p[..., 1], p[..., 2]], -1)


def nozzle_rotation(cfg: CellConfig) -> np.ndarray:
    """Orientation of the TCP while drawing: the nozzle (tool z) pointing straight down,
    the tool x axis as at the home pose projected onto the horizontal (so drawing needs
    no wrist turn away from home). [3, 3], columns = tool axes in the base frame."""
    T_home = forward_kinematics(np.asarray(cfg.robot.home_joints_rad), np.asarray(cfg.robot.tcp_offset_m_rad))
    x = T_home[:3, 0].copy()
    x[2] = 0.0
    if np.linalg.norm(x) < 1e-6:  # home tool x vertical: fall back to the plate's x
        x = _rot_z(np.deg2rad(cfg.plate.yaw_deg)) @ np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    z = np.array([0.0, 0.0, -1.0])
    y = np.cross(z, x)
    return np.stack([x, y, z], -1)


def nozzle_poses(x_mm: np.ndarray, y_mm: np.ndarray, z_mm: np.ndarray, cfg: CellConfig) -> np.ndarray:
    """TCP poses (UR ``[x, y, z, rx, ry, rz]``, m and rad) putting the nozzle tip at these
    plate-frame points, pointing down. Shapes [P] -> [P, 6]."""
    p = plate_to_base_m(x_mm, y_mm, z_mm, cfg.plate)
    rv = matrix_to_rotvec(nozzle_rotation(cfg))
    return np.concatenate([p, np.broadcast_to(rv, p.shape)], -1)


def reachable(
    x_mm: np.ndarray,
    y_mm: np.ndarray,
    z_mm: np.ndarray,
    cfg: CellConfig,
    q_near_rad: np.ndarray | None = None,
    max_joint_step_rad: float = 0.2,
) -> tuple[np.ndarray, np.ndarray]:
    """Whether the arm reaches each nozzle point of a path, pointing down, continuously.

    Every point needs an IK solution. The first point takes the solution nearest
    ``q_near_rad`` (default: the home joints) and every other point the one nearest the
    first point's, so the whole path stays on one arm configuration; a jump larger than
    ``max_joint_step_rad`` on any joint between neighbouring points (a branch switch or a
    pass near the wrist singularity, where joints spin) marks the later point unreachable.
    Vectorised: IK for all points at once (no Python loop over the path).

    Args:
      x_mm, y_mm, z_mm: nozzle points in the plate frame, mm. Shape [P].
      cfg: the cell (plate pose, TCP offset, home joints).
      q_near_rad: joints to start near, rad, [6].
      max_joint_step_rad: largest joint change between neighbouring points, rad.
    Returns:
      (ok [P] bool, q_rad [P, 6] with NaN rows where not reachable).
    """
    T = pose_to_matrix(nozzle_poses(np.atleast_1d(x_mm), np.atleast_1d(y_mm), np.atleast_1d(z_mm), cfg))
    flange = T @ np.linalg.inv(pose_to_matrix(np.asarray(cfg.robot.tcp_offset_m_rad)))
    q_all, valid = inverse_kinematics_all(flange)
    near = np.asarray(cfg.robot.home_joints_rad if q_near_rad is None else q_near_rad, dtype=float)
    q, found = nearest_solution(q_all, valid, near)
    if found.any():
        q, found = nearest_solution(q_all, valid, q[np.argmax(found)])
    step = np.max(np.abs(np.diff(q, axis=0)), axis=1)
    jump = np.concatenate([[False], ~(step <= max_joint_step_rad)])  # NaN steps count as jumps
    ok = found & ~(jump & np.concatenate([[False], found[:-1]]))
    return ok, np.where(ok[:, None], q, np.nan)
