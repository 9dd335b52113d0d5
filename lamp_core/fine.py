"""The fine stage of one level's planner: the optional field search around the coarse goal
(sampled candidates, then Adam on ``sim − λ·dist``, the paper's refinement), the approach step
along the goal camera's optical axis, the pull back towards visited positions, and the fine path.

The :class:`~lamp_core.planner.Planner` composes one :class:`FineStage`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
import torch
from scipy.spatial import cKDTree

from .geometry import camera_quat_from_yaw, canonicalize_quat, step_along_view
from .mixture import SCORE_MIN_WEIGHT, best_component_torch

if TYPE_CHECKING:  # pragma: no cover
    from .planner_config import PlannerConfig


def _qmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of xyzw quaternions ``[..., 4]``."""
    ax, ay, az, aw = a.unbind(-1)
    bx, by, bz, bw = b.unbind(-1)
    return torch.stack([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ], -1)


def _yaw_quat(a: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(a)
    return torch.stack([z, z, torch.sin(a / 2), torch.cos(a / 2)], -1)


def _np_yaw_quat(a: np.ndarray) -> np.ndarray:
    z = np.zeros_like(a)
    return np.stack([z, z, np.sin(a / 2), np.cos(a / 2)], -1)


def _np_qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return _qmul(torch.from_numpy(np.asarray(a, np.float64)), torch.from_numpy(np.asarray(b, np.float64))).numpy()


class FineStage:
    """Fine-stage searches on one field, kept near the ``visited [V, 3]`` positions; ``offsets(n)``
    gives the heading offsets candidates are turned by (the planner's rig headings)."""

    def __init__(self, field_model, visited: np.ndarray, offsets: Callable[[int | None], np.ndarray]):
        self.field = field_model
        self.visited = visited
        self._visited_tree = cKDTree(visited)
        self.offsets = offsets
        self.device = next(field_model.parameters()).device
        self.mixture = getattr(getattr(field_model, "cfg", None), "components", 1) > 1 and SCORE_MIN_WEIGHT < 1.0
        """A mixture field scored by every component (``lamp_core.mixture.SCORE_MIN_WEIGHT`` < 1): poses
        score by their best component; else by the dominant one (the field's ``forward``)."""

    def candidates(self, node: int, base: np.ndarray, cfg: PlannerConfig) -> np.ndarray:
        """Candidate poses ``[C, 7]`` around ``base`` (the best-heading pose of coarse goal ``node``)."""
        rng = np.random.default_rng(cfg.seed + node)
        # Candidate positions: uniform in a disc at the node's height, kept near visited positions.
        n = cfg.n_candidates
        r = cfg.candidate_radius_m * np.sqrt(rng.random(n))
        a = rng.random(n) * 2 * np.pi
        pos = np.repeat(base[None, :3], n, 0)
        pos[:, 0] += r * np.cos(a)
        pos[:, 1] += r * np.sin(a)
        d, _ = self._visited_tree.query(pos)
        pos = pos[d <= cfg.max_offset_from_visited_m]
        pos = np.concatenate([base[None, :3], pos], 0)
        # Headings: the node's own orientation rotated about world z.
        dyaw = self.offsets(cfg.candidate_yaws)
        nyaw = len(dyaw)
        quats = _np_qmul(_np_yaw_quat(dyaw), np.repeat(base[None, 3:], nyaw, 0))  # [Y, 4]
        P = np.concatenate([np.repeat(pos, nyaw, 0), np.tile(quats, (len(pos), 1))], 1)  # [C, 7]
        P[:, 3:] = canonicalize_quat(P[:, 3:])
        return P

    def scores(self, poses: list[np.ndarray], goals: list[np.ndarray], with_kappa: bool = False):
        """One field pass over the poses of every job (``poses[j] [N_j, 7]``); per job, the cosine
        of each pose to the job's goal ``goals[j] [d]`` (and, with ``with_kappa``, κ): lists of ``[N_j]``."""
        sizes = [len(p) for p in poses]
        with torch.inference_mode():
            P = torch.as_tensor(np.concatenate(poses), dtype=torch.float32, device=self.device)
            if self.mixture:  # the best component's cosine, as the coarse stage scores
                Zr = torch.as_tensor(np.repeat(np.stack(goals), sizes, 0), dtype=torch.float32, device=self.device)
                sim, logk = best_component_torch(self.field, P, Zr)
                s = [x.cpu().numpy() for x in torch.split(sim, sizes)]
                return s if not with_kappa else (s, [k.cpu().numpy() for k in torch.split(torch.exp(logk), sizes)])
            mu, logk = self.field(P)
            s = [(m @ torch.as_tensor(z, device=self.device)).cpu().numpy()
                 for m, z in zip(torch.split(mu, sizes), goals)]
            if not with_kappa:
                return s
            return s, [k.cpu().numpy() for k in torch.split(torch.exp(logk), sizes)]

    def batch(self, jobs: list[tuple[np.ndarray, int, np.ndarray, PlannerConfig]]
                    ) -> list[tuple[np.ndarray, float, float]]:
        """The fine stage of several ``(z, node, base, cfg)`` jobs at once: one field pass over all
        candidates of all jobs, one (batched) Adam refinement per group of equal refinement
        settings, one field pass over all refined poses. Per job: ``(pose [7], score, κ)``."""
        if not jobs:
            return []
        goals = [j[0] for j in jobs]
        cands = [self.candidates(node, base, cfg) for _, node, base, cfg in jobs]
        x0 = [P[np.argsort(-s)[: cfg.refine_top]]  # [B_j, 7] the best candidates of job j
              for P, s, (*_, cfg) in zip(cands, self.scores(cands, goals), jobs)]
        xs = [x.copy() for x in x0]
        groups: dict[tuple, list[int]] = {}
        for i, (_, _, _, cfg) in enumerate(jobs):
            if cfg.refine_steps > 0:
                groups.setdefault((cfg.refine_steps, cfg.refine_lr, cfg.lambda_dist), []).append(i)
        for (steps, lr, lam), idx in groups.items():
            Zr = np.repeat(np.stack([jobs[i][0] for i in idx]), [len(x0[i]) for i in idx], 0)
            out = self.refine(Zr, np.concatenate([x0[i] for i in idx]), steps, lr, lam)
            for i, x in zip(idx, np.split(out, np.cumsum([len(x0[i]) for i in idx])[:-1])):
                xs[i] = x
        for x, (*_, cfg) in zip(xs, jobs):  # keep the refined goals near visited positions
            x[:, :3] = self.near_visited(x[:, :3], cfg.max_offset_from_visited_m)
        out = []
        for x, s, k in zip(xs, *self.scores(xs, goals, with_kappa=True)):
            j = int(np.argmax(s))
            out.append((x[j], float(s[j]), float(k[j])))
        return out

    def near_visited(self, xyz: np.ndarray, max_offset: float) -> np.ndarray:
        """Positions ``xyz [N, 3]`` pulled back to within ``max_offset`` m of a visited position."""
        xyz = np.array(xyz, dtype=np.float64)
        d, idx = self._visited_tree.query(xyz)
        far = d > max_offset
        if far.any():
            v = self.visited[idx[far]]
            xyz[far] = v + (xyz[far] - v) * (max_offset / d[far])[:, None]
        return xyz

    def approach_view(self, pose: np.ndarray, cfg: PlannerConfig) -> np.ndarray:
        """``pose [7]`` moved ``cfg.approach_m`` along its optical axis on the floor plane (same
        orientation and height), kept within ``cfg.max_offset_from_visited_m`` of a visited position."""
        if cfg.approach_m <= 0:
            return np.array(pose, dtype=np.float64)
        out = step_along_view(pose, cfg.approach_m)
        out[:3] = self.near_visited(out[None, :3], cfg.max_offset_from_visited_m)[0]
        return out

    @staticmethod
    def path(origin: np.ndarray, gpose: np.ndarray, yaw0: float, yaw1: float, n: int
                   ) -> tuple[np.ndarray, float]:
        """The fine path ``[n, 7]`` (level camera poses, the last exactly ``gpose``) on the straight
        line from the graph point ``origin [3]`` to the goal, heading turning from ``yaw0`` (the
        route's arrival heading) to ``yaw1``; and its length."""
        t = np.linspace(0.0, 1.0, n)[:, None]
        pts = np.asarray(origin, dtype=np.float64)[None, :3] * (1 - t) + np.asarray(gpose)[None, :3] * t
        dyaw = math.remainder(yaw1 - yaw0, 2 * math.pi)
        poses = np.zeros((n, 7))
        poses[:, :3] = pts
        poses[:, 3:] = camera_quat_from_yaw(yaw0 + t[:, 0] * dyaw)
        poses[-1] = gpose
        return poses, float(np.linalg.norm(np.asarray(gpose)[:2] - np.asarray(origin)[:2]))

    def refine(self, Z: np.ndarray, x0: np.ndarray, steps: int, lr: float, lam: float) -> np.ndarray:
        """Adam on ``(dx, dy, dyaw)`` of every row of ``x0 [R, 7]``, maximising ``sim(F(x), Z[r]) −
        λ·‖dt‖`` for the row's own goal ``Z [R, d]``. The loss is a sum of per-row terms and Adam
        is elementwise, so rows are optimised independently: batching changes no answer."""
        dev = self.device
        t0 = torch.as_tensor(x0[:, :3], dtype=torch.float32, device=dev)
        q0 = torch.as_tensor(x0[:, 3:], dtype=torch.float32, device=dev)
        zt = torch.as_tensor(Z, dtype=torch.float32, device=dev)
        dt = torch.zeros(len(x0), 2, device=dev, requires_grad=True)  # x, y offset (m)
        dyaw = torch.zeros(len(x0), device=dev, requires_grad=True)
        opt = torch.optim.Adam([dt, dyaw], lr=lr)
        # Gradients only w.r.t. the offsets (autograd.grad): the shared field's parameters
        # are never written, so concurrent queries on one map are safe.
        for _ in range(steps):
            t = torch.cat([t0[:, :2] + dt, t0[:, 2:]], 1)
            q = _qmul(_yaw_quat(dyaw), q0)
            if self.mixture:
                sim = best_component_torch(self.field, torch.cat([t, q], 1), zt)[0]
            else:
                mu, _ = self.field(torch.cat([t, q], 1))
                sim = (mu * zt).sum(1)
            dist = torch.sqrt((dt ** 2).sum(1) + 1e-12)
            loss = (-(sim) + lam * dist).sum()
            g_dt, g_yaw = torch.autograd.grad(loss, [dt, dyaw])
            dt.grad, dyaw.grad = g_dt, g_yaw
            opt.step()
        with torch.no_grad():
            t = torch.cat([t0[:, :2] + dt, t0[:, 2:]], 1)
            q = _qmul(_yaw_quat(dyaw), q0)
        out = torch.cat([t, q], 1).double().cpu().numpy()
        out[:, 3:] = canonicalize_quat(out[:, 3:])
        return out
