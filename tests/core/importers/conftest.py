"""Shared fixtures of the importer tests: known camera poses and small images."""

from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from lamp_core.geometry import canonicalize_quat, poses_to_matrices


def known_poses(n: int = 7, seed: int = 3) -> np.ndarray:
    """``[n, 7]`` T_world_camera (xyzw canonical): random orientations, spread positions."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform([-5, -5, 0.2], [5, 5, 2.5], size=(n, 3))
    q = canonicalize_quat(Rotation.random(n, random_state=seed).as_quat())
    return np.concatenate([pos, q], axis=1)


def write_png(path: Path, colour: tuple[int, int, int], size=(16, 12)) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", size, colour).save(path)
    return path


def colour(i: int) -> tuple[int, int, int]:
    return ((37 * i + 11) % 256, (91 * i + 40) % 256, (53 * i + 200) % 256)


def assert_same_poses(got: np.ndarray, want: np.ndarray, tol: float = 1e-6) -> None:
    """Compare as matrices (sign-free for quaternions)."""
    assert got.shape == want.shape, (got.shape, want.shape)
    Tg, Tw = poses_to_matrices(got), poses_to_matrices(want)
    err = np.abs(Tg - Tw).max()
    assert err < tol, f"max matrix difference {err:.3e} >= {tol}"
    assert (got[:, 6] >= 0).all(), "quaternions must be canonical (w >= 0)"


@pytest.fixture
def poses7() -> np.ndarray:
    return known_poses()


@pytest.fixture
def kit():
    """Helper functions (conftest modules are not importable by name across test dirs)."""
    from types import SimpleNamespace

    return SimpleNamespace(known_poses=known_poses, write_png=write_png, colour=colour,
                           assert_same_poses=assert_same_poses)
