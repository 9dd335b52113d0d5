"""Poses, quaternions and distances.

A pose array is ``[tx, ty, tz, qx, qy, qz, qw]`` (shape ``[..., 7]``): the camera-to-world
transform ``T_world_camera`` with OpenCV camera axes (x right, y down, z forward), world
z up, metres. Quaternions are Hamilton, unit, **scalar last** (as ROS and scipy); viser's
``wxyz`` is converted at the viewer boundary only.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import LampError

POSE_DIM = 7

# Camera "looking horizontally along +x" in the world: the OpenCV optical frame with
# z forward = world +x, x right = world -y, y down = world -z (REP 103 optical frame).
_R_WORLD_OPTICAL_YAW0 = np.array([[0.0, 0.0, 1.0],
                                  [-1.0, 0.0, 0.0],
                                  [0.0, -1.0, 0.0]])
_Q_WORLD_OPTICAL_YAW0 = tuple(float(v) for v in Rotation.from_matrix(_R_WORLD_OPTICAL_YAW0).as_quat())
"""The same rotation as a quaternion (xyzw): :func:`camera_quat_from_yaw` of a level camera multiplies
it by the yaw's (the same quaternion as the matrix path's, within 1e-15)."""


def canonicalize_quat(q: np.ndarray) -> np.ndarray:
    """Return ``q`` (``[..., 4]`` xyzw) normalised with ``w >= 0`` (q and -q are one rotation).

    Ties (w == 0) are broken on the first non-zero of x, y, z so the result is unique.
    """
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise LampError("zero quaternion cannot be normalised", code="BAD_POSE")
    q = q / n
    sign = np.sign(q[..., 3])
    for i in (0, 1, 2):
        sign = np.where(sign == 0, np.sign(q[..., i]), sign)
    sign = np.where(sign == 0, 1.0, sign)
    return q * sign[..., None]


def canonicalize_poses(poses: np.ndarray) -> np.ndarray:
    """Poses ``[..., 7]`` with canonical quaternions."""
    poses = np.array(poses, dtype=np.float64, copy=True)
    poses[..., 3:] = canonicalize_quat(poses[..., 3:])
    return poses


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """``[..., 4]`` xyzw -> ``[..., 3, 3]`` rotation matrices."""
    q = np.asarray(q, dtype=np.float64)
    shape = q.shape[:-1]
    return Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(*shape, 3, 3)


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """``[..., 3, 3]`` -> canonical ``[..., 4]`` xyzw."""
    R = np.asarray(R, dtype=np.float64)
    shape = R.shape[:-2]
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat().reshape(*shape, 4)
    return canonicalize_quat(q)


def camera_quat_from_yaw(yaw: np.ndarray | float, pitch: np.ndarray | float = 0.0) -> np.ndarray:
    """Quaternion (xyzw) of an OpenCV camera whose optical axis has heading ``yaw``
    (rad, counter-clockwise from world +x, REP 103) and is tilted down by ``pitch`` (rad)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    pitch = np.broadcast_to(np.asarray(pitch, dtype=np.float64), yaw.shape)
    if not np.any(pitch):  # level cameras (every query's): the product yaw ⊗ q0 in closed form
        c, s = np.cos(yaw / 2), np.sin(yaw / 2)
        x0, y0, z0, w0 = _Q_WORLD_OPTICAL_YAW0
        return canonicalize_quat(np.stack([c * x0 - s * y0, c * y0 + s * x0, c * z0 + s * w0, c * w0 - s * z0], -1))
    Rz = Rotation.from_euler("z", yaw.reshape(-1, 1)).as_matrix()  # [N,3,3]
    # Tilt about the camera x axis (right): positive pitch looks down (camera +y is down).
    Rx = Rotation.from_euler("x", -pitch.reshape(-1, 1)).as_matrix()
    R = Rz @ _R_WORLD_OPTICAL_YAW0 @ Rx
    return matrix_to_quat(R).reshape(*yaw.shape, 4)


def yaw_from_camera_quat(q: np.ndarray) -> np.ndarray:
    """Heading (rad, in (-pi, pi]) of the optical axis (camera +z) projected on the floor.

    The third column of the rotation matrix of ``q`` in closed form (its x and y entries are
    ``2(xz + wy)`` and ``2(yz − wx)`` over ``|q|²``; the positive scale does not change the
    angle), so one pose costs no scipy ``Rotation``: the query answer asks this per path pose.
    """
    q = np.asarray(q, dtype=np.float64)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(y * z - w * x, x * z + w * y)


def step_along_view(pose: np.ndarray, distance: float) -> np.ndarray:
    """Camera ``pose [7]`` moved ``distance`` m along its optical axis projected on the floor plane
    (same height and orientation): the approach step of the planner and the node baselines."""
    out = np.array(pose, dtype=np.float64)
    yaw = float(yaw_from_camera_quat(out[3:]))
    out[:2] += distance * np.array([np.cos(yaw), np.sin(yaw)])
    return out


def base_quat_from_yaw(yaw: np.ndarray | float) -> np.ndarray:
    """Quaternion (xyzw) of a REP 103 body frame (x forward, z up) with heading ``yaw``."""
    yaw = np.asarray(yaw, dtype=np.float64)
    return np.stack([np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2), np.cos(yaw / 2)], -1)


def yaw_from_base_quat(q: np.ndarray) -> np.ndarray:
    """Heading of a body frame's x axis projected on the floor."""
    R = quat_to_matrix(q)
    fwd = R[..., :, 0]
    return np.arctan2(fwd[..., 1], fwd[..., 0])


def make_poses(positions: np.ndarray, quats: np.ndarray) -> np.ndarray:
    positions = np.asarray(positions, dtype=np.float64)
    quats = canonicalize_quat(quats)
    return np.concatenate([positions, quats], axis=-1)


def poses_to_matrices(poses: np.ndarray) -> np.ndarray:
    """``[..., 7]`` -> homogeneous ``[..., 4, 4]`` T_world_camera."""
    poses = np.asarray(poses, dtype=np.float64)
    T = np.zeros(poses.shape[:-1] + (4, 4))
    T[..., :3, :3] = quat_to_matrix(poses[..., 3:])
    T[..., :3, 3] = poses[..., :3]
    T[..., 3, 3] = 1.0
    return T


def matrices_to_poses(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    return np.concatenate([T[..., :3, 3], matrix_to_quat(T[..., :3, :3])], axis=-1)


def rotation_angle(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Geodesic angle (rad) between rotations, sign-invariant."""
    q1 = canonicalize_quat(q1)
    q2 = canonicalize_quat(q2)
    d = np.clip(np.abs(np.sum(q1 * q2, axis=-1)), 0.0, 1.0)
    return 2.0 * np.arccos(d)


def polyline_length(points: np.ndarray) -> float:
    points = np.asarray(points, dtype=np.float64)
    if len(points) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity ``dst ≈ s·R·src + t`` from >= 3 point pairs (Umeyama 1991).

    Returns ``(s, R [3,3], t [3])``.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise LampError(f"alignment needs >= 3 matching 3-D point pairs, got {src.shape} and {dst.shape}",
                        code="BAD_ALIGNMENT")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    var_s = (xs ** 2).sum() / len(src)
    if var_s < 1e-12:
        raise LampError("alignment points are all the same point", code="BAD_ALIGNMENT")
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def apply_similarity(poses: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Apply ``x -> s·R·x + t`` to camera poses (orientation rotated by R, not scaled)."""
    T = poses_to_matrices(poses)
    out = T.copy()
    out[..., :3, :3] = R @ T[..., :3, :3]
    out[..., :3, 3] = (s * (R @ T[..., :3, 3, None]))[..., 0] + t
    return matrices_to_poses(out)


# Slab tests: segments and points against axis-aligned boxes (2-D)


def slab_intervals(P: np.ndarray, D: np.ndarray, boxes: np.ndarray,
          tmax: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Parametric overlap of rays ``P + t·D`` (``P, D`` ``[M, 2]``, ``t ∈ [0, tmax]``) with the
    open interiors of ``boxes`` ``[B, 4]``: returns ``(t_enter, t_exit)`` ``[M, B]``."""
    lo = boxes[None, :, :2]  # [1, B, 2]
    hi = boxes[None, :, 2:]
    Pm = P[:, None, :]  # [M, 1, 2]
    zero = (np.abs(D) < 1e-15)[:, None, :]  # [M, 1, 2]
    inv = 1.0 / np.where(np.abs(D) < 1e-15, 1.0, D)[:, None, :]
    t1 = (lo - Pm) * inv  # [M, B, 2]
    t2 = (hi - Pm) * inv
    inside = (Pm > lo) & (Pm < hi)
    tmin_ax = np.where(zero, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    tmax_ax = np.where(zero, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    t_enter = np.maximum(tmin_ax.max(axis=2), 0.0)
    tm = np.asarray(tmax, dtype=np.float64)
    t_exit = np.minimum(tmax_ax.min(axis=2), tm[:, None] if tm.ndim else tm)
    return t_enter, t_exit


def segments_hit_boxes(P: np.ndarray, Q: np.ndarray, boxes: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """``[M]`` whether segment ``P[m] → Q[m]`` (``[M, 2]``) passes through the interior of any box
    ``[B, 4]`` (overlap longer than ``tol`` metres; grazing an edge or a corner is not a hit)."""
    P = np.asarray(P, dtype=np.float64).reshape(-1, 2)
    Q = np.asarray(Q, dtype=np.float64).reshape(-1, 2)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    out = np.zeros(len(P), dtype=bool)
    if len(boxes) == 0 or len(P) == 0:
        return out
    step = max(1, 2_000_000 // max(1, len(boxes)))
    for a in range(0, len(P), step):
        p, d = P[a:a + step], Q[a:a + step] - P[a:a + step]
        te, tx = slab_intervals(p, d, boxes, 1.0)
        overlap = tx - te  # [m, B]; -inf when a degenerate segment misses
        overlap = np.where(overlap > 0, overlap, 0.0) * np.linalg.norm(d, axis=1)[:, None]
        out[a:a + step] = (overlap > tol).any(axis=1)
    return out


def points_in_boxes(xy: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """``[M]`` whether each point ``[M, 2]`` lies strictly inside any box ``[B, 4]``."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    if len(boxes) == 0:
        return np.zeros(len(xy), dtype=bool)
    x, y = xy[:, 0:1], xy[:, 1:2]
    return ((x > boxes[None, :, 0]) & (x < boxes[None, :, 2])
            & (y > boxes[None, :, 1]) & (y < boxes[None, :, 3])).any(axis=1)
