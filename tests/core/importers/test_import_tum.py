import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lamp_core.errors import CaptureError, ConfigError
from lamp_core.geometry import camera_quat_from_yaw, poses_to_matrices
from lamp_core.importers import import_tum, read_tum_trajectory

T0 = 1305031102.175304


def write_traj(path, stamps, poses, header=True):
    lines = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"] if header else []
    for t, p in zip(stamps, poses):
        lines.append(f"{t:.6f} " + " ".join(repr(float(x)) for x in p))
    path.write_text("\n".join(lines) + "\n")
    return path


def test_opencv_roundtrip_with_image_dir(tmp_path, poses7, kit):
    stamps = T0 + np.arange(len(poses7)) * 0.1
    traj = write_traj(tmp_path / "groundtruth.txt", stamps, poses7)
    for i, t in enumerate(stamps):
        kit.write_png(tmp_path / "rgb" / f"{t:.6f}.png", kit.colour(i))
    cap = import_tum(traj, tmp_path / "cap", site="s", level="L1", axes="opencv", images=tmp_path / "rgb")
    kit.assert_same_poses(cap.poses, poses7)
    np.testing.assert_allclose(cap.stamp, stamps, atol=1e-6)
    assert cap.meta["import"]["skipped"] == {}


def test_rep103_body_gets_optical_frame(tmp_path, kit):
    yaws = np.array([0.0, 0.7, -2.0, 3.0])
    body = np.zeros((4, 7))
    body[:, 0] = np.arange(4)
    body[:, 3:] = Rotation.from_euler("z", yaws[:, None]).as_quat()
    stamps = T0 + np.arange(4)
    traj = write_traj(tmp_path / "odom.txt", stamps, body)
    for i, t in enumerate(stamps):
        kit.write_png(tmp_path / "rgb" / f"{t:.6f}.png", kit.colour(i))
    cap = import_tum(traj, tmp_path / "cap", site="s", level="L1", axes="rep103", images=tmp_path / "rgb")
    want = np.concatenate([body[:, :3], camera_quat_from_yaw(yaws)], axis=1)
    kit.assert_same_poses(cap.poses, want)
    R = poses_to_matrices(cap.poses[:1])[0, :3, :3]
    np.testing.assert_allclose(R[:, 2], [1, 0, 0], atol=1e-12)  # optical z = body x (forward)
    np.testing.assert_allclose(R[:, 1], [0, 0, -1], atol=1e-12)  # optical y = down


def test_rgb_list_interpolation_and_max_dt(tmp_path, kit):
    # Constant velocity and constant angular velocity about a fixed axis: linear position
    # and slerp are exact, so interpolated poses equal the analytic truth.
    axis = np.array([0.2, -0.5, 0.8]) / np.linalg.norm([0.2, -0.5, 0.8])
    R0 = Rotation.from_euler("xyz", [0.3, -0.2, 1.0])

    def truth(t):
        t = np.atleast_1d(t) - T0
        pos = np.stack([1 + 0.5 * t, -2 + 0.25 * t, 0.1 * t], axis=1)
        q = (Rotation.from_rotvec(np.outer(0.4 * t, axis)) * R0).as_quat()
        return np.concatenate([pos, q], axis=1)

    traj_t = T0 + np.arange(0, 2.01, 0.2)
    traj = write_traj(tmp_path / "traj.txt", traj_t, truth(traj_t))
    img_t = T0 + np.array([0.05, 0.3, 0.71, 1.99, 3.0])  # the last has no pose within max_dt
    lines = ["# color images", "# timestamp filename"]
    for i, t in enumerate(img_t):
        kit.write_png(tmp_path / "rgb" / f"img{i}.png", kit.colour(i))
        lines.append(f"{t:.6f} rgb/img{i}.png")
    (tmp_path / "rgb.txt").write_text("\n".join(lines) + "\n")
    cap = import_tum(traj, tmp_path / "cap", site="s", level="L1", axes="opencv", rgb_list=tmp_path / "rgb.txt",
                     max_dt=0.11)
    assert len(cap) == 4
    assert cap.meta["import"]["skipped"] == {"no_pose_within_max_dt": 1}
    kit.assert_same_poses(cap.poses, truth(img_t[:4]))

    with pytest.raises(CaptureError, match="none of the 5 images.*max_dt"):
        import_tum(traj, tmp_path / "cap2", site="s", level="L1", axes="opencv", rgb_list=tmp_path / "rgb.txt",
                   max_dt=0.001)


def test_bad_trajectory_lines(tmp_path):
    f = tmp_path / "t.txt"
    f.write_text("# c\n1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 1\n")
    with pytest.raises(CaptureError, match=r"t.txt, row 3, column 'qw': 7 fields"):
        read_tum_trajectory(f)
    f.write_text("1.0 0 0 0 0 0 0 1\n2.0 0 x 0 0 0 0 1\n")
    with pytest.raises(CaptureError, match=r"row 2, column 'ty': not a number: 'x'"):
        read_tum_trajectory(f)
    f.write_text("1.0 0 0 0 0 0 0 0\n")
    with pytest.raises(CaptureError, match=r"row 1, column 'qw': zero quaternion"):
        read_tum_trajectory(f)
    f.write_text("1.0 0 0 0 0 0 0 1\n1.0 1 0 0 0 0 0 1\n")
    with pytest.raises(CaptureError, match=r"row 2, column 'timestamp'.*twice"):
        read_tum_trajectory(f)
    f.write_text("# only comments\n")
    with pytest.raises(CaptureError, match="no poses"):
        read_tum_trajectory(f)


def test_bad_images_and_arguments(tmp_path, kit):
    traj = write_traj(tmp_path / "t.txt", [T0], [[0, 0, 0, 0, 0, 0, 1]])
    kit.write_png(tmp_path / "rgb" / "frame1.png", (1, 1, 1))
    with pytest.raises(CaptureError, match=r"frame1.png.*not a timestamp.*--rgb-list"):
        import_tum(traj, tmp_path / "c", site="s", level="L1", axes="opencv", images=tmp_path / "rgb")
    (tmp_path / "rgb.txt").write_text(f"{T0} rgb/missing.png\n")
    with pytest.raises(CaptureError, match=r"rgb.txt, row 1, column 'filename'.*missing.png.*not found"):
        import_tum(traj, tmp_path / "c", site="s", level="L1", axes="opencv", rgb_list=tmp_path / "rgb.txt")
    with pytest.raises(ConfigError, match="axes"):
        import_tum(traj, tmp_path / "c", site="s", level="L1", axes="enu", images=tmp_path / "rgb")
