"""ROS 1 / ROS 2 bags -> capture (via the pure-Python ``rosbags`` package).

Images come from one or more ``sensor_msgs/Image`` (``rgb8``, ``bgr8``, ``rgba8``,
``bgra8``, ``mono8``) or ``sensor_msgs/CompressedImage`` (JPEG, PNG) topics. Each image
is posed at its ``header.stamp`` (acquisition time, not record time) as

    T_map_optical(t) = T_map_odom(t) · T_odom_base(t) · T_base_optical

composed along the tf tree from ``map_frame`` to the camera frame (default: the image's
``header.frame_id``). Transforms come from ``/tf`` and ``/tf_static``
(``tf2_msgs/TFMessage``) and, with ``odom_topic``, from ``nav_msgs/Odometry``
(``header.frame_id -> child_frame_id``, which then replaces any tf edge to that child).
``camera_in_base`` gives a fixed ``base -> camera`` transform ``x,y,z,qx,qy,qz,qw``
instead of looking the camera up in tf. Time-varying edges are interpolated at the
image stamp: position linear, rotation slerp. If the camera frame has REP 103 axes
(``camera_link``: x forward, z up) rather than optical axes (``*_optical_frame``: z
forward, x right, y down), pass ``camera_axes="rep103"`` and the fixed rotation
(x, y, z, w) = (-0.5, 0.5, -0.5, 0.5) is appended.

Images that cannot be posed — stamped before the first or after the last sample of a
moving edge, or inside a gap longer than ``max_gap`` seconds — are skipped and counted
by reason in ``meta["import"]["skipped"]`` (and logged). A missing path between the
frames, an unknown topic or a damaged message is an error.

With several image topics, images whose stamps lie within ``group_dt`` seconds form one
``trajectory_step`` (one robot pose seen by several cameras).
"""

from __future__ import annotations

import io
import logging
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ..capture import Capture
from ..errors import CaptureError, ConfigError
from ..geometry import canonicalize_quat
from .common import DEFAULT_ENCODER, Q_BODY_OPTICAL, CaptureBuilder, parse_pose7

log = logging.getLogger(__name__)

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
TF_TYPE = "tf2_msgs/msg/TFMessage"
ODOM_TYPE = "nav_msgs/msg/Odometry"
CAMERA_AXES = ("optical", "rep103")
VIRTUAL_CAMERA = "lamp_camera_from_camera_in_base"
RAW_ENCODINGS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3, "8uc4": 4}


def _frame(name: str) -> str:
    return str(name).strip().lstrip("/")


def _stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _matrix(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q).as_matrix()
    T[:3, 3] = t
    return T


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


@dataclass
class _Edge:
    parent: str
    child: str
    source: str  # topic
    static: bool
    times: list = field(default_factory=list)  # ns
    poses: list = field(default_factory=list)  # [7] xyzw
    _prep: Any = None

    def add(self, t_ns: int, pose7: np.ndarray) -> None:
        self.times.append(int(t_ns))
        self.poses.append(np.asarray(pose7, dtype=np.float64))
        self._prep = None

    def prepare(self) -> None:
        t = np.asarray(self.times, dtype=np.int64)
        p = np.asarray(self.poses, dtype=np.float64)
        order = np.argsort(t, kind="stable")
        t, p = t[order], p[order]
        # keep the last sample of identical stamps
        keep = np.append(t[1:] != t[:-1], True)
        t, p = t[keep], p[keep]
        self.t_ns = t
        self.t0 = int(t[0])
        self.ts = (t - self.t0).astype(np.float64) * 1e-9  # seconds since first sample [K]
        self.p = p
        self.slerp = Slerp(self.ts, Rotation.from_quat(p[:, 3:])) if len(t) > 1 else None
        self._prep = True

    def at(self, t_ns: int, max_gap: float) -> tuple[np.ndarray | None, str | None]:
        """T_parent_child at ``t_ns`` or (None, reason)."""
        if self.static:
            return _matrix(self.poses[-1][:3], self.poses[-1][3:]), None
        if self._prep is None:
            self.prepare()
        t = self.t_ns
        if t_ns < t[0]:
            return None, "before_first_pose"
        if t_ns > t[-1]:
            return None, "after_last_pose"
        i = int(np.searchsorted(t, t_ns, side="right")) - 1
        if t[i] == t_ns:
            return _matrix(self.p[i, :3], self.p[i, 3:]), None
        gap = (t[i + 1] - t[i]) * 1e-9
        if max_gap > 0 and gap > max_gap:
            return None, "pose_gap"
        s = (t_ns - self.t0) * 1e-9
        a = (t_ns - t[i]) / (t[i + 1] - t[i])
        pos = (1 - a) * self.p[i, :3] + a * self.p[i + 1, :3]
        return _matrix(pos, self.slerp([s]).as_quat()[0]), None

    def span(self) -> str:
        if self.static:
            return f"{self.parent}->{self.child} (static, {self.source})"
        return (f"{self.parent}->{self.child} ({self.source}, {len(self.times)} samples, "
                f"{min(self.times) * 1e-9:.3f}..{max(self.times) * 1e-9:.3f} s)")


class TfTree:
    """Transforms by child frame (a tf tree: one parent per child)."""

    def __init__(self, bag: str):
        self.bag = bag
        self.edges: dict[str, _Edge] = {}

    def add(self, parent: str, child: str, t_ns: int, pose7: np.ndarray, *, static: bool, source: str,
            override: bool = False) -> None:
        parent, child = _frame(parent), _frame(child)
        if not parent or not child:
            raise CaptureError(f"transform with empty frame id ({parent!r} -> {child!r}) on {source}",
                               file=self.bag, column="frame_id")
        if parent == child:
            raise CaptureError(f"transform from frame {parent!r} to itself on {source}", file=self.bag,
                               column="child_frame_id")
        e = self.edges.get(child)
        if e is not None and e.source != source:
            if e.source.startswith("odometry") and not override:
                return  # the odometry topic owns this edge; tf copies of it are ignored
            if not override:
                raise CaptureError(f"frame {child!r} is published both on {e.source} (parent {e.parent!r}) and on "
                                   f"{source} (parent {parent!r})", file=self.bag, column="child_frame_id")
            e = None
        if e is not None and e.parent != parent:
            raise CaptureError(f"frame {child!r} has two parents on {source}: {e.parent!r} and {parent!r}",
                               file=self.bag, column="child_frame_id")
        if e is None:
            e = _Edge(parent, child, source, static)
            self.edges[child] = e
        e.add(t_ns, pose7)

    def frames(self) -> list[str]:
        return sorted({e.child for e in self.edges.values()} | {e.parent for e in self.edges.values()})

    def _chain(self, frame: str) -> list[str]:
        out, seen = [frame], {frame}
        while frame in self.edges:
            frame = self.edges[frame].parent
            if frame in seen:
                raise CaptureError(f"tf loop through frame {frame!r}", file=self.bag)
            out.append(frame)
            seen.add(frame)
        return out

    def path(self, target: str, source: str) -> tuple[list[str], list[str]]:
        """Frames from ``source`` up to the common ancestor, and from ``target`` up to it."""
        if target not in self.frames() and source not in self.frames():
            raise CaptureError(f"frames {target!r} and {source!r} are not in the bag's transforms; "
                               f"known frames: {self.frames()}", file=self.bag)
        for f in (target, source):
            if f not in self.frames():
                raise CaptureError(f"frame {f!r} is not in the bag's transforms; known frames: {self.frames()}"
                                   + (" — without localisation (no map->odom) use --map-frame odom "
                                      "(poses then drift with odometry) and align with --align"
                                      if f == target else ""), file=self.bag)
        up_s, up_t = self._chain(source), self._chain(target)
        common = next((f for f in up_s if f in set(up_t)), None)
        if common is None:
            raise CaptureError(
                f"no transform path between {target!r} and {source!r}: {target!r} belongs to the tree rooted "
                f"at {up_t[-1]!r}, {source!r} to the tree rooted at {up_s[-1]!r}; transforms: "
                f"{[e.span() for e in self.edges.values()]}", file=self.bag)
        return up_s[:up_s.index(common) + 1], up_t[:up_t.index(common) + 1]

    def lookup(self, target: str, source: str, t_ns: int, max_gap: float,
               chains: tuple[list[str], list[str]]) -> tuple[np.ndarray | None, str | None]:
        """T_target_source at ``t_ns`` (or None and the reason)."""
        up_s, up_t = chains
        T_root_s = np.eye(4)
        for f in up_s[:-1]:  # compose child -> parent up to the common ancestor
            T, why = self.edges[f].at(t_ns, max_gap)
            if T is None:
                return None, why
            T_root_s = T @ T_root_s
        T_root_t = np.eye(4)
        for f in up_t[:-1]:
            T, why = self.edges[f].at(t_ns, max_gap)
            if T is None:
                return None, why
            T_root_t = T @ T_root_t
        return _inv(T_root_t) @ T_root_s, None


def _open_reader(src: Path, typestore: str | None):
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError as e:  # pragma: no cover - rosbags is a dependency
        raise CaptureError(f"reading bags needs the package 'rosbags': {e}") from e
    if not src.exists():
        raise CaptureError("bag not found", file=str(src))
    if src.is_dir():
        if (src / "metadata.yaml").is_file():
            paths, ros2 = [src], True
        else:
            bags = sorted(src.glob("*.bag"))
            if not bags:
                raise CaptureError("directory is neither a ROS 2 bag (metadata.yaml) nor holds ROS 1 .bag files",
                                   file=str(src))
            paths, ros2 = bags, False
    elif src.suffix == ".bag":
        paths, ros2 = [src], False
    elif src.suffix in (".db3", ".mcap"):
        if not (src.parent / "metadata.yaml").is_file():
            raise CaptureError("a ROS 2 bag is a directory with metadata.yaml; none beside this file",
                               file=str(src))
        paths, ros2 = [src.parent], True
    else:
        raise CaptureError("not a bag: expected a ROS 1 .bag file or a ROS 2 bag directory", file=str(src))
    names = {s.value: s for s in Stores}
    if typestore is None:
        store = Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC
    elif typestore in names:
        store = names[typestore]
    else:
        raise ConfigError(f"typestore = {typestore!r}: must be one of {sorted(names)}", pointer="typestore")
    return AnyReader(paths, default_typestore=get_typestore(store)), paths


def _decode_raw(msg, where: dict):
    from PIL import Image

    enc = str(msg.encoding).strip().lower()
    if enc not in RAW_ENCODINGS:
        hint = " (a depth or 16-bit image? choose the colour topic)" if enc in ("16uc1", "32fc1", "mono16") else ""
        raise CaptureError(f"unsupported image encoding {msg.encoding!r}{hint}; supported: "
                           f"{sorted(RAW_ENCODINGS)} or a CompressedImage topic", column="encoding", **where)
    ch = RAW_ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if h <= 0 or w <= 0:
        raise CaptureError(f"empty image ({w}x{h})", column="width", **where)
    if step < w * ch or data.size < h * step:
        raise CaptureError(f"{data.size} data bytes for a {w}x{h} {enc} image with step {step} "
                           f"(need {h * step}, step >= {w * ch}): truncated message?", column="data", **where)
    a = data[:h * step].reshape(h, step)[:, :w * ch].reshape(h, w, ch) if ch > 1 else \
        data[:h * step].reshape(h, step)[:, :w]
    if enc in ("bgr8", "8uc3"):
        a = a[..., ::-1]
    elif enc == "bgra8":
        a = a[..., [2, 1, 0]]
    elif enc in ("rgba8", "8uc4"):
        a = a[..., :3]
    return Image.fromarray(np.ascontiguousarray(a), mode="L" if ch == 1 else "RGB")


def _check_compressed(msg, where: dict) -> tuple[bytes, str]:
    from PIL import Image, UnidentifiedImageError

    fmt = str(msg.format).lower()
    if "compresseddepth" in fmt:
        raise CaptureError(f"compressed depth image (format {msg.format!r}); choose the colour topic",
                           column="format", **where)
    data = bytes(np.asarray(msg.data, dtype=np.uint8).tobytes())
    if data[:3] == b"\xff\xd8\xff":
        ext = ".jpg"
    elif data[:8] == b"\x89PNG\r\n\x1a\n":
        ext = ".png"
    else:
        ext = ""
    try:
        with Image.open(io.BytesIO(data)) as im:
            im.verify()
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise CaptureError(f"cannot decode the compressed image (format {msg.format!r}): {e}", column="data",
                           **where) from None
    return data, ext


def _topic_listing(reader) -> str:
    return ", ".join(f"{name} ({info.msgtype}, {info.msgcount} msgs)" for name, info in sorted(reader.topics.items()))


def import_rosbag(src: str | os.PathLike, out: str | os.PathLike, *, site: str, level: str,
                  image_topics: str | list[str], map_frame: str = "map", camera_frame: str | None = None,
                  odom_topic: str | None = None, camera_in_base: str | np.ndarray | None = None,
                  base_frame: str | None = None, camera_axes: str = "optical",
                  tf_topics: tuple[str, ...] = ("/tf", "/tf_static"), every: int = 1, max_gap: float = 1.0,
                  group_dt: float = 0.02, typestore: str | None = None, encoder: str = DEFAULT_ENCODER,
                  align: str | os.PathLike | None = None, frame_id: str | None = None, elevation: float = 0.0,
                  overwrite: bool = False) -> Capture:
    """Import images of ``image_topics`` from bag ``src`` posed in ``map_frame``."""
    topics_req = [image_topics] if isinstance(image_topics, str) else list(image_topics or [])
    if not topics_req:
        raise ConfigError("image_topics: name at least one image topic (--image-topic)", pointer="image_topics")
    if camera_axes not in CAMERA_AXES:
        raise ConfigError(f"camera_axes = {camera_axes!r}: must be one of {CAMERA_AXES}", pointer="camera_axes")
    if not isinstance(every, int) or every < 1:
        raise ConfigError(f"every = {every!r}: must be an integer >= 1", pointer="every")
    for name, v in (("max_gap", max_gap), ("group_dt", group_dt)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ConfigError(f"{name} = {v!r}: must be a finite number >= 0 (seconds)", pointer=name)
    if len(topics_req) > 1 and (camera_frame or camera_in_base is not None):
        raise ConfigError("camera_frame / camera_in_base describe one camera; with several image topics each "
                          "camera is found from its images' header.frame_id", pointer="camera_frame")
    if camera_in_base is not None and camera_frame:
        raise ConfigError("give camera_frame (look the camera up in tf) or camera_in_base (a fixed base->camera "
                          "transform), not both", pointer="camera_in_base")
    cam_in_base = None
    if camera_in_base is not None:
        cam_in_base = (parse_pose7(camera_in_base, "--camera-in-base") if isinstance(camera_in_base, str)
                       else np.asarray(camera_in_base, dtype=np.float64).reshape(7))
    map_frame = _frame(map_frame)
    src = Path(src)
    bag = str(src)
    reader, paths = _open_reader(src, typestore)
    try:
        reader.open()
    except CaptureError:
        raise
    except Exception as e:  # noqa: BLE001 - AnyReaderError, ReaderError, truncated files ...
        raise CaptureError(f"cannot open the bag ({type(e).__name__}): {e}", file=bag) from None
    try:
        return _import_open(reader, paths, bag, out, topics_req, site=site, level=level, map_frame=map_frame,
                            camera_frame=_frame(camera_frame) if camera_frame else None, odom_topic=odom_topic,
                            cam_in_base=cam_in_base, base_frame=base_frame, camera_axes=camera_axes,
                            tf_topics=tf_topics, every=every, max_gap=float(max_gap), group_dt=float(group_dt),
                            encoder=encoder, align=align, frame_id=frame_id or map_frame, elevation=elevation,
                            overwrite=overwrite)
    finally:
        try:
            reader.close()
        except Exception:  # noqa: BLE001
            pass


def _messages(reader, conns, bag: str):
    try:
        for conn, rec_t, raw in reader.messages(connections=conns):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as e:  # noqa: BLE001
                raise CaptureError(f"cannot decode a {conn.msgtype} message on {conn.topic} at record time "
                                   f"{rec_t * 1e-9:.6f} s: {e}", file=bag, column=conn.topic) from None
            yield conn, rec_t, msg
    except CaptureError:
        raise
    except Exception as e:  # noqa: BLE001 - truncated chunk, bad index, ...
        raise CaptureError(f"cannot read the bag ({type(e).__name__}): {e}; is it truncated?", file=bag) from None


def _import_open(reader, paths, bag, out, topics_req, *, site, level, map_frame, camera_frame, odom_topic,
                 cam_in_base, base_frame, camera_axes, tf_topics, every, max_gap, group_dt, encoder, align,
                 frame_id, elevation, overwrite) -> Capture:
    topics = reader.topics
    for t in topics_req:
        if t not in topics:
            raise CaptureError(f"image topic {t!r} is not in the bag; topics: {_topic_listing(reader)}",
                               file=bag, column="--image-topic")
        if topics[t].msgtype not in IMAGE_TYPES:
            raise CaptureError(f"topic {t!r} has type {topics[t].msgtype}, expected one of {IMAGE_TYPES}",
                               file=bag, column="--image-topic")
    if odom_topic is not None:
        if odom_topic not in topics:
            raise CaptureError(f"odometry topic {odom_topic!r} is not in the bag; topics: {_topic_listing(reader)}",
                               file=bag, column="--odom-topic")
        if topics[odom_topic].msgtype != ODOM_TYPE:
            raise CaptureError(f"topic {odom_topic!r} has type {topics[odom_topic].msgtype}, expected {ODOM_TYPE}",
                               file=bag, column="--odom-topic")
    tf_present = [t for t in tf_topics if t in topics and topics[t].msgtype == TF_TYPE]
    if not tf_present and odom_topic is None:
        raise CaptureError(f"the bag has no transforms ({' or '.join(tf_topics)} of type {TF_TYPE}) and no "
                           f"odometry topic was given (--odom-topic); topics: {_topic_listing(reader)}", file=bag)

    # -- pass 1: transforms -----------------------------------------------------------------
    tree = TfTree(bag)
    pose_conns = [c for c in reader.connections if c.topic in tf_present or c.topic == odom_topic]
    odom_child = None
    for conn, _rec_t, msg in _messages(reader, pose_conns, bag):
        if conn.topic == odom_topic:
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            pose = np.array([p.x, p.y, p.z, q.x, q.y, q.z, q.w], dtype=np.float64)
            if not np.isfinite(pose).all() or np.linalg.norm(pose[3:]) < 1e-9:
                raise CaptureError(f"invalid odometry pose at {_stamp_ns(msg.header.stamp) * 1e-9:.6f} s",
                                   file=bag, column=odom_topic)
            pose[3:] /= np.linalg.norm(pose[3:])
            odom_child = _frame(msg.child_frame_id)
            tree.add(msg.header.frame_id, msg.child_frame_id, _stamp_ns(msg.header.stamp), pose, static=False,
                     source=f"odometry {odom_topic}", override=True)
            continue
        static = conn.topic.endswith("tf_static")
        for tr in msg.transforms:
            tt, rr = tr.transform.translation, tr.transform.rotation
            pose = np.array([tt.x, tt.y, tt.z, rr.x, rr.y, rr.z, rr.w], dtype=np.float64)
            n = np.linalg.norm(pose[3:])
            if not np.isfinite(pose).all() or n < 1e-9:
                raise CaptureError(f"invalid transform {tr.header.frame_id}->{tr.child_frame_id} at "
                                   f"{_stamp_ns(tr.header.stamp) * 1e-9:.6f} s", file=bag, column=conn.topic)
            pose[3:] /= n
            tree.add(tr.header.frame_id, tr.child_frame_id, _stamp_ns(tr.header.stamp), pose, static=static,
                     source=conn.topic)
    if cam_in_base is not None:
        base = _frame(base_frame) if base_frame else (odom_child or "base_link")
        tree.add(base, VIRTUAL_CAMERA, 0, cam_in_base, static=True, source="--camera-in-base", override=True)
        camera_frame = VIRTUAL_CAMERA

    # -- pass 2: images ---------------------------------------------------------------------
    R_opt = np.eye(4)
    if camera_axes == "rep103":
        R_opt[:3, :3] = Rotation.from_quat(Q_BODY_OPTICAL).as_matrix()
    chains: dict[str, tuple] = {}
    counts = {t: 0 for t in topics_req}
    skipped: dict[str, int] = {}
    zero_stamp = 0
    notes: list[str] = []
    rows: list[tuple[int, str, np.ndarray, str]] = []  # (stamp ns, topic, pose [7], rel image)
    img_conns = [c for c in reader.connections if c.topic in topics_req]
    safe_topic = {t: re.sub(r"[^A-Za-z0-9_.-]+", "_", t.strip("/")) or "image" for t in topics_req}
    warned_axes: set[str] = set()
    srcs = tuple(paths)
    with CaptureBuilder(Path(out), overwrite=overwrite, sources=srcs) as b:
        for conn, rec_t, msg in _messages(reader, img_conns, bag):
            topic = conn.topic
            k = counts[topic]
            counts[topic] += 1
            if k % every:
                continue
            where = {"file": bag, "row": k + 1}
            t_ns = _stamp_ns(msg.header.stamp)
            if t_ns == 0:
                zero_stamp += 1
                t_ns = int(rec_t)
            cam = camera_frame or _frame(msg.header.frame_id)
            if not cam:
                raise CaptureError(f"image on {topic} has an empty header.frame_id; pass --camera-frame",
                                   column="header.frame_id", **where)
            if cam not in chains:
                chains[cam] = tree.path(map_frame, cam)
                looks_rep103 = cam != VIRTUAL_CAMERA and "optical" not in cam
                if camera_axes == "optical" and looks_rep103 and cam not in warned_axes:
                    warned_axes.add(cam)
                    notes.append(f"camera frame {cam!r} has no 'optical' in its name; its axes were taken as "
                                 f"optical (z forward). If they are REP 103 (x forward), pass --camera-axes rep103")
            T, why = tree.lookup(map_frame, cam, t_ns, max_gap, chains[cam])
            if T is None:
                skipped[why] = skipped.get(why, 0) + 1
                continue
            T = T @ R_opt
            pose = np.concatenate([T[:3, 3], canonicalize_quat(Rotation.from_matrix(T[:3, :3]).as_quat())])
            hint = f"{safe_topic[topic]}/{t_ns:019d}"
            if conn.msgtype.endswith("CompressedImage"):
                data, ext = _check_compressed(msg, where)
                rel = b.add_image_bytes(data, hint + (ext or ".img")) if ext else \
                    b.add_image_pil(_pil_from_bytes(data), hint + ".png")
            else:
                rel = b.add_image_pil(_decode_raw(msg, where), hint + ".png")
            rows.append((t_ns, topic, pose, rel))
        n_seen = sum(-(-c // every) for c in counts.values())
        if skipped:
            log.warning("%d of %d images skipped (no pose at their stamp): %s", sum(skipped.values()), n_seen,
                        skipped)
        if zero_stamp:
            notes.append(f"{zero_stamp} images had header.stamp = 0; their record time was used instead")
        if not rows:
            spans = [e.span() for e in tree.edges.values() if not e.static]
            raise CaptureError(f"none of the {n_seen} images could be posed ({skipped}); moving transforms: "
                               f"{spans}. Are the image stamps and the transform stamps on the same clock?",
                               file=bag)
        rows.sort(key=lambda r: (r[0], topics_req.index(r[1])))
        steps, step, start, seen = [], -1, None, set()
        for t_ns, topic, _, _ in rows:
            if start is None or (t_ns - start) * 1e-9 > group_dt or topic in seen:
                step, start, seen = step + 1, t_ns, set()
            seen.add(topic)
            steps.append(step)
        stamps = np.asarray([r[0] for r in rows], dtype=np.float64) * 1e-9
        meta = {"import": {"format": "rosbag", "source": bag, "image_topics": topics_req, "map_frame": map_frame,
                           "camera_frame": camera_frame, "camera_axes": camera_axes, "odom_topic": odom_topic,
                           "camera_in_base": None if cam_in_base is None else cam_in_base.tolist(),
                           "n_images_seen": n_seen, "n_images": len(rows), "skipped": skipped,
                           "max_gap_s": max_gap, "notes": notes,
                           "transforms": [e.span() for e in tree.edges.values()]}}
        for note in notes:
            log.warning(note)
        return b.finish(site=site, level=level, encoder=encoder, poses=np.stack([r[2] for r in rows]),
                        ids=[f"{i:06d}_{safe_topic[r[1]]}" for i, r in enumerate(rows)], images=[r[3] for r in rows],
                        steps=np.asarray(steps, np.int64), stamps=stamps, frame_id=frame_id, elevation=elevation,
                        meta=meta, align=align)


def _pil_from_bytes(data: bytes):
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        return im.convert("RGB")
