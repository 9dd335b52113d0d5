"""ROS 1 and ROS 2 bags written with rosbags' own writers, read back through the importer.

Every moving transform has constant linear velocity and a constant angular rate about a
fixed axis, so linear interpolation and slerp are exact and the poses at image stamps
can be compared with the analytic truth to 1e-6.
"""

import io

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from lamp_core.errors import CaptureError
from lamp_core.geometry import matrices_to_poses, poses_to_matrices
from lamp_core.importers import Q_BODY_OPTICAL, import_rosbag
from lamp_core.importers.cli import main as cli_main

BASE_NS = 1_700_000_000 * 10**9
B_CAM = np.array([0.2, 0.05, 1.0, *Rotation.from_euler("y", 0.1).as_quat()])  # base_link -> camera_link
B_LEFT = np.array([0.0, 0.3, 1.1, *(Rotation.from_euler("z", np.pi / 2) * Rotation.from_quat(Q_BODY_OPTICAL)).as_quat()])
AX = np.array([0.1, 0.2, 0.97]) / np.linalg.norm([0.1, 0.2, 0.97])


def T_map_odom(t):
    return np.array([1.0 + 0.02 * t, -0.5 + 0.01 * t, 0.0,
                     *(Rotation.from_rotvec(0.01 * t * AX) * Rotation.from_euler("z", 0.2)).as_quat()])


def T_odom_base(t):
    return np.array([0.5 * t, 0.2 * t, 0.0, *Rotation.from_euler("z", 0.3 * t).as_quat()])


def truth_optical(ts, extra=B_CAM, optical=True):
    out = []
    for t in ts:
        T = poses_to_matrices(T_map_odom(t)) @ poses_to_matrices(T_odom_base(t)) @ poses_to_matrices(extra)
        if optical:
            T = T @ poses_to_matrices(np.array([0, 0, 0, *Q_BODY_OPTICAL]))
        out.append(T)
    return matrices_to_poses(np.stack(out))


def image_array(i, w=6, h=4):
    a = np.zeros((h, w, 3), np.uint8)
    a[..., 0], a[..., 1], a[..., 2] = 10 + i, 100 + i, 200 - i
    return a


class BagWriter:
    def __init__(self, path, ros2: bool):
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        self.ros2 = ros2
        self.ts = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
        if "tf2_msgs/msg/TFMessage" not in self.ts.types:
            self.ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms",
                                                "tf2_msgs/msg/TFMessage"))
        if ros2:
            from rosbags.rosbag2 import Writer
            self.w = Writer(path, version=9)
        else:
            from rosbags.rosbag1 import Writer
            self.w = Writer(path)
        self.w.open()
        self.conns = {}
        self.T = self.ts.types

    def header(self, t_ns, frame):
        stamp = self.T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9)
        if self.ros2:
            return self.T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)
        return self.T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame)

    def write(self, topic, msgtype, msg, t_ns):
        if topic not in self.conns:
            self.conns[topic] = self.w.add_connection(topic, msgtype, typestore=self.ts)
        data = self.ts.serialize_cdr(msg, msgtype) if self.ros2 else self.ts.serialize_ros1(msg, msgtype)
        self.w.write(self.conns[topic], t_ns, data)

    def transform(self, t_ns, parent, child, p):
        T = self.T
        tr = T["geometry_msgs/msg/Transform"](translation=T["geometry_msgs/msg/Vector3"](x=p[0], y=p[1], z=p[2]),
                                              rotation=T["geometry_msgs/msg/Quaternion"](x=p[3], y=p[4], z=p[5], w=p[6]))
        return T["geometry_msgs/msg/TransformStamped"](header=self.header(t_ns, parent), child_frame_id=child,
                                                       transform=tr)

    def tf(self, topic, t_ns, items):
        msg = self.T["tf2_msgs/msg/TFMessage"](transforms=[self.transform(t_ns, *it) for it in items])
        self.write(topic, "tf2_msgs/msg/TFMessage", msg, t_ns)

    def odom(self, topic, t_ns, p):
        T = self.T
        pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
                                           orientation=T["geometry_msgs/msg/Quaternion"](x=p[3], y=p[4], z=p[5], w=p[6]))
        v = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        msg = T["nav_msgs/msg/Odometry"](
            header=self.header(t_ns, "odom"), child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=T["geometry_msgs/msg/Twist"](linear=v, angular=v),
                                                             covariance=np.zeros(36)))
        self.write(topic, "nav_msgs/msg/Odometry", msg, t_ns)

    def image(self, topic, t_ns, frame, rgb, encoding="rgb8", pad=0, rec_ns=None):
        h, w, _ = rgb.shape
        a = rgb[..., ::-1] if encoding == "bgr8" else rgb
        rows = np.concatenate([a.reshape(h, w * 3), np.zeros((h, pad), np.uint8)], axis=1)
        msg = self.T["sensor_msgs/msg/Image"](header=self.header(t_ns, frame), height=h, width=w, encoding=encoding,
                                              is_bigendian=0, step=w * 3 + pad, data=rows.reshape(-1).copy())
        self.write(topic, "sensor_msgs/msg/Image", msg, rec_ns or t_ns)

    def compressed(self, topic, t_ns, frame, rgb):
        buf = io.BytesIO()
        Image.fromarray(rgb).save(buf, format="PNG")
        msg = self.T["sensor_msgs/msg/CompressedImage"](header=self.header(t_ns, frame), format="png",
                                                        data=np.frombuffer(buf.getvalue(), np.uint8).copy())
        self.write(topic, "sensor_msgs/msg/CompressedImage", msg, t_ns)

    def close(self):
        self.w.close()


def ns(t):
    return BASE_NS + int(round(t * 1e9))


IMG_T = [-0.5, 0.13, 0.37, 0.61, 0.85, 1.29, 1.77, 2.5]  # first and last lie outside the transforms


def write_tf_bag(path, ros2):
    b = BagWriter(path, ros2)
    b.tf("/tf_static", ns(0), [("base_link", "camera_link", B_CAM),
                               ("camera_link", "camera_optical_frame", [0, 0, 0, *Q_BODY_OPTICAL])])
    for k in range(0, 41):  # odom->base at 20 Hz over [0, 2] s
        t = k * 0.05
        b.tf("/tf", ns(t), [("odom", "base_link", T_odom_base(t))])
        if k % 10 == 0:  # map->odom at 2 Hz
            b.tf("/tf", ns(t), [("map", "odom", T_map_odom(t))])
    for i, t in enumerate(IMG_T):
        b.image("/camera/image_raw", ns(t), "camera_optical_frame", image_array(i), pad=4,
                rec_ns=ns(t) + 30_000_000)  # recorded 30 ms after acquisition: stamps must win
    b.close()


@pytest.mark.parametrize("ros2", [False, True], ids=["ros1", "ros2"])
def test_tf_chain_roundtrip(tmp_path, ros2, kit):
    bag = tmp_path / ("b" if ros2 else "b.bag")
    write_tf_bag(bag, ros2)
    cap = import_rosbag(bag, tmp_path / "cap", site="s", level="L1", image_topics="/camera/image_raw")
    inside = [t for t in IMG_T if 0.0 <= t <= 2.0]
    kit.assert_same_poses(cap.poses, truth_optical(inside))
    np.testing.assert_allclose(cap.stamp, [BASE_NS * 1e-9 + t for t in inside], atol=1e-6)
    skipped = cap.meta["import"]["skipped"]
    assert skipped == {"before_first_pose": 1, "after_last_pose": 1}
    assert list(cap.steps) == list(range(len(inside)))
    # raw rgb8 with row padding decoded to the right pixels
    first = IMG_T.index(inside[0])
    px = Image.open(cap.root / cap.images[0]).convert("RGB").getpixel((2, 1))
    assert px == tuple(int(v) for v in image_array(first)[1, 2])


def test_odometry_with_camera_in_base_and_rep103(tmp_path, kit):
    bag = tmp_path / "odom_bag"
    b = BagWriter(bag, ros2=True)
    for k in range(0, 21):
        t = k * 0.1
        b.odom("/odom", ns(t), T_odom_base(t))
        b.tf("/tf", ns(t), [("map", "odom", T_map_odom(t)),
                            ("odom", "base_link", [9, 9, 9, 0, 0, 0, 1])])  # stale tf copy: /odom wins
    ts = [0.05, 0.5, 1.234, 1.9]
    for i, t in enumerate(ts):
        b.compressed("/cam/compressed", ns(t), "whatever", image_array(i))
    b.close()
    cam = ",".join(repr(float(x)) for x in B_CAM)
    cap = import_rosbag(bag, tmp_path / "cap", site="s", level="L1", image_topics=["/cam/compressed"],
                        odom_topic="/odom", camera_in_base=cam, camera_axes="rep103")
    kit.assert_same_poses(cap.poses, truth_optical(ts))
    assert all(p.endswith(".png") for p in cap.images)
    assert Image.open(cap.root / cap.images[2]).convert("RGB").getpixel((0, 0)) == tuple(
        int(v) for v in image_array(2)[0, 0])


def test_two_cameras_grouped_into_steps(tmp_path, kit):
    bag = tmp_path / "multi"
    b = BagWriter(bag, ros2=True)
    b.tf("/tf_static", ns(0), [("base_link", "camera_link", B_CAM),
                               ("camera_link", "front_optical", [0, 0, 0, *Q_BODY_OPTICAL]),
                               ("base_link", "left_optical", B_LEFT), ("map", "odom", T_map_odom(0.0))])
    for k in range(0, 21):
        b.tf("/tf", ns(k * 0.1), [("odom", "base_link", T_odom_base(k * 0.1))])
    ts = [0.2, 0.7, 1.2]
    for i, t in enumerate(ts):
        b.image("/front/image", ns(t), "front_optical", image_array(i), encoding="bgr8")
        b.image("/left/image", ns(t + 0.004), "left_optical", image_array(i + 5))
    b.close()
    cap = import_rosbag(bag, tmp_path / "cap", site="s", level="L1", image_topics=["/front/image", "/left/image"])
    assert len(cap) == 6
    assert list(cap.steps) == [0, 0, 1, 1, 2, 2]

    def static_truth(t, extra, optical):
        T = poses_to_matrices(T_map_odom(0.0)) @ poses_to_matrices(T_odom_base(t)) @ poses_to_matrices(extra)
        if optical:
            T = T @ poses_to_matrices(np.array([0, 0, 0, *Q_BODY_OPTICAL]))
        return T

    want = []
    for t in ts:
        want += [static_truth(t, B_CAM, True), static_truth(t + 0.004, B_LEFT, False)]
    kit.assert_same_poses(cap.poses, matrices_to_poses(np.stack(want)))
    # bgr8 was swapped back to RGB
    assert Image.open(cap.root / cap.images[0]).convert("RGB").getpixel((0, 0)) == tuple(
        int(v) for v in image_array(0)[0, 0])


def test_errors_are_clear(tmp_path):
    bag = tmp_path / "b.bag"
    write_tf_bag(bag, ros2=False)
    with pytest.raises(CaptureError, match=r"image topic '/nope' is not in the bag; topics: .*/camera/image_raw "
                                           r"\(sensor_msgs/msg/Image, 8 msgs\).*/tf"):
        import_rosbag(bag, tmp_path / "c1", site="s", level="L1", image_topics="/nope")
    with pytest.raises(CaptureError, match=r"frame 'world' is not in the bag's transforms; known frames: "
                                           r"\['base_link', 'camera_link', 'camera_optical_frame', 'map', 'odom'\]"):
        import_rosbag(bag, tmp_path / "c2", site="s", level="L1", image_topics="/camera/image_raw",
                      map_frame="world")
    with pytest.raises(CaptureError, match=r"topic '/tf' has type tf2_msgs/msg/TFMessage, expected"):
        import_rosbag(bag, tmp_path / "c3", site="s", level="L1", image_topics="/tf")
    data = bag.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(CaptureError, match=r"cut.bag: cannot (open|read) the bag"):
        import_rosbag(cut, tmp_path / "c4", site="s", level="L1", image_topics="/camera/image_raw")
    assert not (tmp_path / "c4").exists()


def test_unposable_images_are_an_error_not_silence(tmp_path):
    bag = tmp_path / "late"
    b = BagWriter(bag, ros2=True)
    b.tf("/tf_static", ns(0), [("map", "cam", [0, 0, 0, 0, 0, 0, 1])])
    for k in range(5):
        b.tf("/tf", ns(k * 0.1), [("cam", "cam_optical", [k * 0.1, 0, 0, 0, 0, 0, 1])])
    b.image("/img", ns(100.0), "cam_optical", image_array(0))  # stamped on another clock
    b.close()
    with pytest.raises(CaptureError, match=r"none of the 1 images could be posed.*after_last_pose.*same clock"):
        import_rosbag(bag, tmp_path / "c", site="s", level="L1", image_topics="/img")


def test_cli_rosbag(tmp_path, capsys):
    bag = tmp_path / "b.bag"
    write_tf_bag(bag, ros2=False)
    rc = cli_main(["import", "rosbag", str(bag), "--image-topic", "/camera/image_raw", "--map-frame", "map",
                   "--out", str(tmp_path / "cap"), "--site", "lab", "--every", "2"])
    assert rc == 0
    captured = capsys.readouterr()
    assert '"n_poses": 3' in captured.out  # images 0, 2, 4, 6 kept by --every 2; image 0 is before the poses
    assert "skipped 1 image" in captured.err
