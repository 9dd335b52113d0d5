"""Synthetic multi-camera traversals shared by the graph and sampling tests."""

from __future__ import annotations

import numpy as np

from lamp_core.geometry import camera_quat_from_yaw

RIG = 4
RIG_OFFSET_M = 0.1


def rig_capture(pos: np.ndarray, heading: np.ndarray, cams: int = RIG, offset: float = RIG_OFFSET_M):
    """Poses ``[S*cams, 7]`` and steps ``[S*cams]`` of a rig: camera 0 at the robot position
    looking along ``heading``, camera c turned by c*2pi/cams and shifted ``offset`` m along
    its optical axis."""
    s = len(pos)
    poses = np.zeros((s * cams, 7))
    for c in range(cams):
        yaw = heading + c * 2 * np.pi / cams
        p = pos.copy()
        if c:
            p[:, 0] += offset * np.cos(yaw)
            p[:, 1] += offset * np.sin(yaw)
        poses[c::cams, :3] = p
        poses[c::cams, 3:] = camera_quat_from_yaw(yaw)
    return poses, np.repeat(np.arange(s), cams)
