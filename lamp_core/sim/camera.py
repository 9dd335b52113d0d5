"""The simulated sensor (:class:`SemanticCamera`): camera poses -> unit embeddings of what
they would see (see the :mod:`lamp_core.sim` docstring for the model)."""

from __future__ import annotations

import math

import numpy as np

from ..errors import LampError
from ..geometry import segments_hit_boxes, slab_intervals, wrap_angle
from .config import SimConfig
from .world import World

CHUNK = 4096
"""Cameras per vectorised batch of the semantic camera."""


class SemanticCamera:
    """The simulated sensor: camera poses -> unit embeddings of what they would see.

    ``encoder`` is any text encoder (``embed_text(list[str]) -> [M, d]``); each description
    and background is embedded once.
    """

    def __init__(self, world: World, cfg: SimConfig, encoder):
        self.world, self.cfg, self.encoder = world, cfg, encoder
        self.bg_texts = world.background_texts()
        bg_index = {t: i for i, t in enumerate(self.bg_texts)}
        self.zone_bg = np.array([bg_index[g] for g in world.zone_grounds], dtype=np.int64)  # [Z]
        self.facade_bg = np.array([bg_index[f] for f in world.facades], dtype=np.int64)  # [B]
        self.default_bg = bg_index[world.default_ground]
        descs = [o.description for o in world.objects]
        emb = np.asarray(encoder.embed_text(descs + self.bg_texts), dtype=np.float64)  # [O + T, d]
        self.dim = int(encoder.dim)
        if emb.shape != (len(descs) + len(self.bg_texts), self.dim):
            raise LampError(f"encoder {getattr(encoder, 'id', encoder)!r} returned shape {emb.shape} for "
                            f"{len(descs) + len(self.bg_texts)} texts, expected dim {self.dim}",
                            code="WRONG_DIMENSION")
        self.obj_emb = emb[: len(descs)]  # [O, d]
        self.bg_emb = emb[len(descs):]  # [T, d]
        objs = world.objects
        self.centers = np.array([o.center for o in objs], dtype=np.float64).reshape(-1, 3)  # [O, 3]
        self.sizes = np.array([o.size for o in objs], dtype=np.float64).reshape(-1, 3)  # [O, 3]
        self.area = self.sizes[:, :2].max(axis=1) * self.sizes[:, 2] if len(objs) else np.zeros(0)  # [O]
        self.radius = 0.5 * np.hypot(self.sizes[:, 0], self.sizes[:, 1])  # [O]

    # -- geometry ---------------------------------------------------------------------
    def object_weights(self, positions: np.ndarray, yaws: np.ndarray) -> np.ndarray:
        """``[N, O]`` mixture weight of each object for cameras at ``positions [N, 3]`` with
        optical-axis headings ``yaws [N]`` (0 = not visible)."""
        cfg = self.cfg
        positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        yaws = np.asarray(yaws, dtype=np.float64).reshape(-1)
        N, O = len(positions), len(self.centers)
        W = np.zeros((N, O))
        if O == 0 or N == 0:
            return W
        half_h = np.deg2rad(cfg.hfov_deg) / 2
        half_v = np.deg2rad(cfg.vfov_deg) / 2
        pitch = np.deg2rad(cfg.camera_pitch_deg)
        v_lo, v_hi = -pitch - half_v, -pitch + half_v  # elevation interval seen
        for a in range(0, N, CHUNK):
            pos, yaw = positions[a:a + CHUNK], yaws[a:a + CHUNK]
            dxy = self.centers[None, :, :2] - pos[:, None, :2]  # [C, O, 2]
            dh = np.linalg.norm(dxy, axis=2)  # [C, O]
            dz = self.centers[None, :, 2] - pos[:, None, 2]  # [C, O]
            d3 = np.sqrt(dh ** 2 + dz ** 2)
            r = self.radius[None, :]
            in_range = dh - r <= cfg.max_range_m
            bearing = np.abs(wrap_angle(np.arctan2(dxy[..., 1], dxy[..., 0]) - yaw[:, None]))  # [C, O]
            hw = np.where(dh > r, np.arcsin(np.clip(r / np.maximum(dh, 1e-9), 0, 1)), np.pi)  # angular half-width
            frac_h = np.clip((half_h + hw - bearing) / (2 * hw), 0.0, 1.0)  # part of the width in view
            near = np.maximum(dh - r, 0.1)
            top = self.centers[None, :, 2] + self.sizes[None, :, 2] / 2 - pos[:, None, 2]
            bot = self.centers[None, :, 2] - self.sizes[None, :, 2] / 2 - pos[:, None, 2]
            in_v = (np.arctan2(top, near) >= v_lo) & (np.arctan2(bot, near) <= v_hi)
            a_rel = self.area[None, :] / (np.maximum(d3, 0.1) ** 2 * cfg.salience_solid_angle_sr)  # [C, O]
            w = a_rel / (1.0 + a_rel)  # soft cap at 1: still grows as the camera closes in
            w = w * frac_h * (in_range & in_v)
            ci, oi = np.nonzero(w > 0)
            if len(ci) and len(self.world.boxes):
                occ = segments_hit_boxes(pos[ci, :2], self.centers[oi, :2], self.world.boxes)
                w[ci[occ], oi[occ]] = 0.0
            W[a:a + CHUNK] = w
        return W

    def background(self, positions: np.ndarray, yaws: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Background of each camera: ``ground [N]`` and ``facade [N]`` indices into
        ``bg_texts`` (facade -1 when no building is in range) and the facade's image fraction ``f [N]``."""
        cfg, world = self.cfg, self.world
        positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        yaws = np.asarray(yaws, dtype=np.float64).reshape(-1)
        N = len(positions)
        ground = np.full(N, self.default_bg, dtype=np.int64)
        facade = np.full(N, -1, dtype=np.int64)
        frac = np.zeros(N)
        half_v = np.deg2rad(cfg.vfov_deg) / 2
        pitch = np.deg2rad(cfg.camera_pitch_deg)
        for a in range(0, N, CHUNK):
            pos, yaw = positions[a:a + CHUNK], yaws[a:a + CHUNK]
            d = np.stack([np.cos(yaw), np.sin(yaw)], axis=1)  # [C, 2]
            dist = np.full(len(pos), np.inf)
            if len(world.boxes):
                te, tx = slab_intervals(pos[:, :2], d, world.boxes, cfg.max_range_m)  # [C, B]
                te = np.where(tx - te > 1e-9, te, np.inf)
                b = np.argmin(te, axis=1)
                dist = te[np.arange(len(pos)), b]
                hit = np.isfinite(dist)
                facade[a:a + CHUNK] = np.where(hit, self.facade_bg[b], -1)
                h_rel = world.heights[b] - pos[:, 2]  # roof above the camera
                dd = np.maximum(dist, 0.1)
                up = np.minimum(np.arctan2(h_rel, dd), -pitch + half_v)
                down = np.maximum(-np.arctan2(pos[:, 2], dd), -pitch - half_v)
                f = np.clip((up - down) / (2 * half_v), 0.0, 1.0)
                frac[a:a + CHUNK] = np.where(hit, f, 0.0)
            look = 0.5 * np.minimum(dist, cfg.max_range_m)
            gp = pos[:, :2] + look[:, None] * d  # [C, 2] ground point between camera and facade
            if len(world.zones):
                z = world.zones
                inz = ((gp[:, None, 0] >= z[None, :, 0]) & (gp[:, None, 0] <= z[None, :, 2])
                       & (gp[:, None, 1] >= z[None, :, 1]) & (gp[:, None, 1] <= z[None, :, 3]))  # [C, Z]
                anyz = inz.any(axis=1)
                first = np.argmax(inz, axis=1)
                ground[a:a + CHUNK] = np.where(anyz, self.zone_bg[first], self.default_bg)
        return ground, facade, frac

    # -- embeddings -------------------------------------------------------------------
    def clean_mixture(self, positions: np.ndarray, yaws: np.ndarray, parts: list | None = None) -> np.ndarray:
        """``[N, d]`` float64 unnormalised mixture ``Σ w e(desc) + w_bg ((1-f) e(ground) + f e(facade))``.
        ``parts``: a list to append this batch's terms to, ``(W [N, O], ground [N], facade [N], f [N])``."""
        W = self.object_weights(positions, yaws)  # [N, O]
        ground, facade, f = self.background(positions, yaws)
        if parts is not None:
            parts.append((W, ground, facade, f))
        mix = W @ self.obj_emb if self.obj_emb.size else np.zeros((len(W), self.dim))  # [N, d]
        bg = (1.0 - f)[:, None] * self.bg_emb[ground]
        has = facade >= 0
        bg[has] += f[has, None] * self.bg_emb[facade[has]]
        return mix + self.cfg.background_weight * bg

    def render(self, positions: np.ndarray, yaws: np.ndarray,
               rng: np.random.Generator | None = None, observations: list | None = None) -> np.ndarray:
        """``[N, d]`` float32 unit embeddings (noise from ``rng``; none when ``cfg.noise == 0``).
        ``observations``: a list to append the per-object observations of each batch to
        (:meth:`observations_of`), computed from the same terms as the image-level embeddings."""
        positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        yaws = np.asarray(yaws, dtype=np.float64).reshape(-1)
        out = np.zeros((len(positions), self.dim), dtype=np.float32)  # [N, d]
        rng = rng or np.random.default_rng(self.cfg.seed)
        for a in range(0, len(positions), CHUNK):
            parts: list | None = [] if observations is not None else None
            u = self.clean_mixture(positions[a:a + CHUNK], yaws[a:a + CHUNK], parts)  # [C, d]
            if observations is not None and parts:
                observations.append(self._batch_observations(positions[a:a + CHUNK], yaws[a:a + CHUNK], a,
                                                             *parts[0]))
            n = np.linalg.norm(u, axis=1, keepdims=True)
            if np.any(n < 1e-12):
                raise LampError("semantic camera produced an empty view (background_weight 0 and no "
                                "object in view); set background_weight > 0", code="SIM_EMPTY_VIEW")
            u = u / n
            if self.cfg.noise > 0:
                u = u + self.cfg.noise * rng.standard_normal(u.shape) / math.sqrt(self.dim)
            out[a:a + CHUNK] = (u / np.linalg.norm(u, axis=1, keepdims=True)).astype(np.float32)
        return out

    # -- per-object observations (optional capture output) ------------------------------
    def _batch_observations(self, pos: np.ndarray, yaw: np.ndarray, first: int, W: np.ndarray,
                            ground: np.ndarray, facade: np.ndarray, f: np.ndarray) -> dict[str, np.ndarray]:
        ci, oi = np.nonzero(W > 0)  # visible (camera, object) pairs
        dxy = self.centers[oi, :2] - pos[ci, :2]
        return {"camera": (ci + first).astype(np.int32), "object": oi.astype(np.int32),
                "bearing": wrap_angle(np.arctan2(dxy[:, 1], dxy[:, 0]) - yaw[ci]).astype(np.float32),
                "range_m": np.linalg.norm(dxy, axis=1).astype(np.float32),
                "weight": W[ci, oi].astype(np.float32), "ground": ground.astype(np.int32),
                "facade": facade.astype(np.int32), "facade_frac": f.astype(np.float32)}

    def observations_of(self, batches: list[dict[str, np.ndarray]]):
        """The :class:`lamp_core.observations.Observations` of a :meth:`render`'s ``observations``
        batches: each visible object's description embedding at its bearing and range from the
        camera (the centre's, floor plane; exact: an idealised per-object detector with depth),
        with its weight in the image-level mixture, and each camera's background terms. The
        item table is the objects' description embeddings, then the background texts'."""
        from ..observations import Observations

        cat = {k: np.concatenate([b[k] for b in batches]) if batches else np.zeros(0)
               for k in ("camera", "object", "bearing", "range_m", "weight", "ground", "facade", "facade_frac")}
        O = len(self.obj_emb)
        table = np.concatenate([self.obj_emb, self.bg_emb], 0).astype(np.float32)  # [O + T, d]
        return Observations(camera=cat["camera"], item=cat["object"], bearing=cat["bearing"],
                            range_m=cat["range_m"], weight=cat["weight"], items=table,
                            ground=cat["ground"] + O, facade=np.where(cat["facade"] >= 0, cat["facade"] + O, -1),
                            facade_frac=cat["facade_frac"], background_weight=float(self.cfg.background_weight))
