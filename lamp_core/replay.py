"""Replay poses: where the map's own field is asked again when the map is updated.

A map keeps the camera poses of its traversal, thinned to one robot pose (all its cameras) every
``REPLAY_STEP_M`` metres driven, as ``replay.npy`` (float32 ``[R, 7]``, T_world_camera, xyzw).
They are what a robot run provided (poses, no embeddings). An update (:mod:`lamp_core.update`)
evaluates the current field at them and uses its outputs as targets, so that the field keeps what
it knew where the new drive did not go. The queries never read them: their role is ``update``
and they are not part of a bundle's served bytes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

REPLAY_FILE = "replay.npy"
REPLAY_STEP_M = 1.0
"""Default spacing (m, along the traversal) of the robot poses kept for replay. On campus (0.5 m
capture steps, four cameras) it keeps every second step: about 25k poses, 0.7 MB."""


def replay_poses(poses: np.ndarray, steps: np.ndarray, step_m: float = REPLAY_STEP_M) -> np.ndarray:
    """The cameras of one robot pose every ``step_m`` metres driven ``[R, 7]`` (float32), steps in
    order; a step's position is its first camera's. ``step_m`` 0 keeps every pose."""
    poses = np.asarray(poses, dtype=np.float64)
    steps = np.asarray(steps).reshape(-1)
    if len(poses) == 0:
        return np.zeros((0, 7), np.float32)
    if step_m <= 0:
        return poses.astype(np.float32)
    order = np.argsort(steps, kind="stable")
    uniq, first, inv = np.unique(steps[order], return_index=True, return_inverse=True)
    hub = poses[order[first], :3]
    keep = [0]
    acc = 0.0
    for s in range(1, len(uniq)):
        acc += float(np.linalg.norm(hub[s] - hub[s - 1]))
        if acc >= step_m:
            keep.append(s)
            acc = 0.0
    mask = np.isin(inv, np.asarray(keep))
    return poses[order[mask]].astype(np.float32)


def save_replay(path: Path, poses: np.ndarray) -> None:
    np.save(path, np.ascontiguousarray(poses, dtype=np.float32))


def load_replay(path: Path) -> np.ndarray:
    """``[R, 7]`` float64; BundleError if malformed."""
    from .errors import BundleError

    try:
        arr = np.load(path, allow_pickle=False)
    except Exception as e:  # noqa: BLE001 - a bad file is a bad bundle
        raise BundleError(f"{path}: cannot read the replay poses: {e}") from None
    if arr.ndim != 2 or arr.shape[1] != 7 or not np.all(np.isfinite(arr)):
        raise BundleError(f"{path}: replay poses must be [R, 7] finite numbers, got {arr.shape}")
    return arr.astype(np.float64)
