"""Synthetic multi-level sites for the site tests: grid graphs and a field with known answers."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from lamp_core.geometry import camera_quat_from_yaw
from lamp_core.graph import TopoGraph
from lamp_core.lampmap import LampMap
from lamp_core.site import Site, parse_site

DIM = 32


def grid_graph(n: int = 6, spacing: float = 2.0, z: float = 1.2) -> TopoGraph:
    """An n × n grid of nodes at height ``z`` with straight traversed edges."""
    xs, ys = np.meshgrid(np.arange(n) * spacing, np.arange(n) * spacing)
    pos = np.stack([xs.ravel(), ys.ravel(), np.full(n * n, z)], 1)
    poses = np.concatenate([pos, camera_quat_from_yaw((np.arange(n * n) % 4) * np.pi / 2)], 1)
    edges, polys = [], []
    for i in range(n * n):
        r, c = divmod(i, n)
        for j in ([i + 1] if c + 1 < n else []) + ([i + n] if r + 1 < n else []):
            edges.append((i, j))
            polys.append(np.stack([pos[i], (pos[i] + pos[j]) / 2, pos[j]]))
    lengths = [float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) for p in polys]
    return TopoGraph(poses=poses, source_index=np.arange(n * n), edges=np.array(edges),
                     lengths=np.array(lengths), polylines=polys)


def unit(i: int) -> np.ndarray:
    e = np.zeros(DIM, np.float32)
    e[i] = 1.0
    return e


class SpotField(nn.Module):
    """A field whose embedding is ``unit(0)`` everywhere except near ``spots``: a Gaussian bump
    of ``unit(k)`` around each ``(x, y, k)`` — the place a goal ``unit(k)`` is found."""

    def __init__(self, spots: list[tuple[float, float, int]], sigma: float = 1.5):
        super().__init__()
        self.spots = torch.tensor([[x, y] for x, y, _ in spots], dtype=torch.float32).reshape(-1, 2)
        self.dirs = torch.tensor(np.stack([unit(k) for _, _, k in spots]) if spots else np.zeros((0, DIM)),
                                 dtype=torch.float32)
        self.sigma = sigma
        self.scale = nn.Parameter(torch.ones(1))

    def forward(self, x: torch.Tensor):
        t = x[:, :2]
        base = torch.tensor(unit(0)).expand(len(x), DIM) * 0.3
        if len(self.spots):
            w = torch.exp(-((t[:, None, :] - self.spots[None]) ** 2).sum(-1) / (2 * self.sigma ** 2))  # [N, S]
            base = base + (w @ self.dirs) * self.scale
        mu = base / base.norm(dim=1, keepdim=True)
        return mu, torch.full((len(x),), 3.0)

    def predict(self, poses: np.ndarray):
        with torch.inference_mode():
            mu, logk = self(torch.as_tensor(np.asarray(poses), dtype=torch.float32))
        return mu.numpy(), torch.exp(logk).numpy()


def level_map(site: str, level: str, elevation: float, spots, *, encoder: str = "test:enc", dim: int = DIM,
              n: int = 6) -> LampMap:
    meta = {"site": site, "level": level, "elevation": elevation, "encoder": encoder, "embedding_dim": dim}
    return LampMap(meta, SpotField(spots), grid_graph(n, z=elevation + 1.2))


def site_doc(levels=("L1", "L2", "L3"), *, stairs=True, lift_levels=None) -> dict:
    """Three 10 m × 10 m levels 4 m apart; a lift at (0, 0) serving ``lift_levels`` (default all)
    and stairs L1-L2 at (10, 10)."""
    doc = {"format": "lamp-site/1", "site": "test-site", "robot_speed_mps": 1.0,
           "levels": {lv: {"elevation": 4.0 * i} for i, lv in enumerate(levels)},
           "lifts": [{"id": "LIFT-A", "levels": list(lift_levels or levels),
                      "doors": {lv: {"x": 0.0, "y": 0.0, "yaw": 0.0} for lv in (lift_levels or levels)},
                      "time_s": 20.0, "travel_s_per_m": 1.0}],
           "stairs": []}
    if stairs:
        doc["stairs"].append({"id": "STAIRS-A", "type": "stairs", "length_m": 8.0,
                              "ends": [{"level": levels[0], "x": 10.0, "y": 10.0},
                                       {"level": levels[1], "x": 10.0, "y": 10.0}]})
    return doc


def make_site(spots_by_level: dict[str, list], doc: dict | None = None, **kw) -> Site:
    doc = doc or site_doc()
    spec = parse_site(doc, "test-site.yaml")
    maps = {lv: level_map(spec.site, lv, spec.levels[lv].elevation, spots_by_level.get(lv, []), **kw)
            for lv in spec.levels}
    return Site(spec, maps)
