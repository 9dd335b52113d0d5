import numpy as np
import pytest
import torch

from lamp_core.field import LanguageField, field_preset
from lamp_core.geometry import camera_quat_from_yaw
from lamp_core.graph import TopoGraph


def grid_graph(n: int = 6, spacing: float = 2.0) -> TopoGraph:
    """An n × n grid of nodes (4 headings mixed) with straight traversed edges."""
    xs, ys = np.meshgrid(np.arange(n) * spacing, np.arange(n) * spacing)
    pos = np.stack([xs.ravel(), ys.ravel(), np.full(n * n, 1.2)], 1)
    yaws = (np.arange(n * n) % 4) * np.pi / 2
    poses = np.concatenate([pos, camera_quat_from_yaw(yaws)], 1)
    edges, polys = [], []
    for i in range(n * n):
        r, c = divmod(i, n)
        for j in ([i + 1] if c + 1 < n else []) + ([i + n] if r + 1 < n else []):
            edges.append((i, j))
            mid = (pos[i] + pos[j]) / 2
            polys.append(np.stack([pos[i], mid, pos[j]]))
    lengths = [float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) for p in polys]
    return TopoGraph(poses=poses, source_index=np.arange(n * n), edges=np.array(edges),
                     lengths=np.array(lengths), polylines=polys)


@pytest.fixture
def toy_graph() -> TopoGraph:
    return grid_graph()


@pytest.fixture
def toy_field():
    torch.manual_seed(0)
    f = LanguageField(field_preset("tiny", 32), pos_offset=[5.0, 5.0, 1.2], pos_scale=[6.0, 6.0, 1.0])
    return f.eval()
