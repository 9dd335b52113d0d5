"""Importers: pose datasets users already have -> ``lamp-capture/1``.

Each ``import_<format>(src, out, *, site, level, encoder, ...) -> Capture`` reads one
format, converts every pose to ``T_world_camera`` with OpenCV camera axes (x right,
y down, z forward) and canonical ``qx, qy, qz, qw`` quaternions, copies the images into
``<out>/images/``, optionally aligns the whole capture to the fleet's map frame with a
similarity transform (``align=POINTS.csv``, see :mod:`.align`), writes the capture
atomically and returns it as read back (so it is validated like any capture).

Formats (see ``docs/real-data.md``): :func:`import_nerfstudio` (``transforms.json``),
:func:`import_colmap` (text or binary model), :func:`import_tum` (TUM trajectory plus
images named by timestamp or an ``rgb.txt`` list) and :func:`import_rosbag` (ROS 1
``.bag`` or ROS 2 bag directory, images plus ``/tf`` or odometry).

Every problem with an input file raises :class:`~lamp_core.errors.CaptureError` naming
the file, the row (line or record) and the column (field) where known. Images that
cannot be given a pose (no pose close enough in time) are skipped and counted in the
returned capture's ``meta["import"]["skipped"]``; nothing is dropped silently.
"""

from __future__ import annotations

from .common import DEFAULT_ENCODER, Q_BODY_OPTICAL, body_to_optical, interpolate_poses
from .align import AlignmentResult, align_poses, read_alignment_points
from .nerfstudio import import_nerfstudio
from .colmap import import_colmap, read_colmap_model
from .tum import import_tum, read_tum_trajectory
from .rosbag import import_rosbag

FORMATS = ("nerfstudio", "colmap", "tum", "rosbag")

__all__ = [
    "DEFAULT_ENCODER", "FORMATS", "Q_BODY_OPTICAL", "body_to_optical", "interpolate_poses",
    "AlignmentResult", "align_poses", "read_alignment_points", "import_nerfstudio", "import_colmap",
    "read_colmap_model",
    "import_tum", "read_tum_trajectory", "import_rosbag",
]
