import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lamp_core import geometry as g
from lamp_core.errors import LampError


def test_canonical_quaternion_sign_invariance():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(100, 4))
    a = g.canonicalize_quat(q)
    b = g.canonicalize_quat(-q)
    np.testing.assert_allclose(a, b)
    assert np.all(a[:, 3] >= 0)
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0)


def test_zero_quaternion_rejected():
    with pytest.raises(LampError, match="zero quaternion"):
        g.canonicalize_quat(np.zeros(4))


def test_yaw_roundtrip_and_optical_axes():
    yaws = np.linspace(-3.0, 3.0, 13)
    q = g.camera_quat_from_yaw(yaws)
    np.testing.assert_allclose(g.yaw_from_camera_quat(q), yaws, atol=1e-12)
    R = g.quat_to_matrix(q[6])  # yaw 0: optical axis along world +x, image y down = world -z
    np.testing.assert_allclose(R[:, 2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R[:, 1], [0, 0, -1], atol=1e-12)
    # REP 103 camera_link -> optical rotation from docs-conventions.md
    np.testing.assert_allclose(g.camera_quat_from_yaw(0.0), [-0.5, 0.5, -0.5, 0.5], atol=1e-12)


def test_pitch_looks_down():
    R = g.quat_to_matrix(g.camera_quat_from_yaw(0.0, 0.3))
    assert R[2, 2] < 0


def test_base_yaw_roundtrip():
    yaws = np.array([0.0, 1.0, -2.5])
    np.testing.assert_allclose(g.yaw_from_base_quat(g.base_quat_from_yaw(yaws)), yaws, atol=1e-12)


def test_matrix_roundtrip_and_rotation_angle():
    rng = np.random.default_rng(1)
    poses = np.concatenate([rng.normal(size=(20, 3)), g.canonicalize_quat(rng.normal(size=(20, 4)))], 1)
    back = g.matrices_to_poses(g.poses_to_matrices(poses))
    np.testing.assert_allclose(back, poses, atol=1e-10)
    assert np.allclose(g.rotation_angle(poses[:, 3:], -poses[:, 3:]), 0, atol=1e-6)


def test_umeyama_recovers_similarity():
    rng = np.random.default_rng(2)
    src = rng.normal(size=(6, 3))
    R = g.quat_to_matrix(g.canonicalize_quat(rng.normal(size=4)))
    s, t = 2.5, np.array([1.0, -2.0, 0.5])
    dst = s * src @ R.T + t
    s2, R2, t2 = g.umeyama(src, dst)
    assert s2 == pytest.approx(s)
    np.testing.assert_allclose(R2, R, atol=1e-9)
    np.testing.assert_allclose(t2, t, atol=1e-9)
    with pytest.raises(LampError):
        g.umeyama(src[:2], dst[:2])


def test_polyline_length():
    assert g.polyline_length(np.array([[0, 0, 0], [3, 4, 0], [3, 4, 1]])) == pytest.approx(6.0)
    assert g.polyline_length(np.zeros((1, 3))) == 0.0


def test_camera_yaw_closed_form_matches_the_rotation_matrix():
    """The oracle of the closed form: the optical axis of scipy's rotation matrix (any norm, both signs)."""
    from scipy.spatial.transform import Rotation

    q = np.random.default_rng(3).normal(size=(2000, 4))
    fwd = Rotation.from_quat(q).as_matrix()[:, :, 2]
    ref = np.arctan2(fwd[:, 1], fwd[:, 0])
    for qq in (q, -q, 5 * q):
        d = np.angle(np.exp(1j * (g.yaw_from_camera_quat(qq) - ref)))
        assert np.abs(d).max() < 1e-12
    assert g.yaw_from_camera_quat(q[0]).shape == ()


def test_step_along_view_moves_on_the_floor_along_the_optical_axis():
    for yaw in (0.0, 0.7, -2.5):
        pose = np.concatenate([[1.0, 2.0, 1.2], g.camera_quat_from_yaw(yaw, pitch=0.1)])
        out = g.step_along_view(pose, 2.0)
        np.testing.assert_allclose(out[:2], [1.0 + 2.0 * np.cos(yaw), 2.0 + 2.0 * np.sin(yaw)], atol=1e-9)
        np.testing.assert_allclose(out[2:], pose[2:])  # height and orientation kept
        assert out is not pose and pose[0] == 1.0  # the input is not modified


def test_level_camera_quaternion_closed_form_matches_the_matrix_path():
    yaws = np.concatenate([np.arange(-32, 33) * np.pi / 16, np.random.default_rng(0).uniform(-7, 7, 500)])
    Rz = Rotation.from_euler("z", yaws.reshape(-1, 1)).as_matrix()
    want = g.matrix_to_quat(Rz @ g._R_WORLD_OPTICAL_YAW0)  # the general path at pitch 0
    np.testing.assert_allclose(g.camera_quat_from_yaw(yaws), want, atol=1e-12)
