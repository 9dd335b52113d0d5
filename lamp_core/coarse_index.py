"""The coarse stage's index of one level: the field's output at every coarse pose, scored per query.

**Rows.** Node ``i`` at heading ``h`` is row ``i·H + h``; edge support point ``j`` at heading ``h``
is row ``K·H + j·H + h`` (``H`` rig headings, :func:`lamp_core.coarse.turned`). A row's pose is
computed from the graph when it is needed, never cached.

**Two forms** (``PlannerConfig.coarse_sketch_dims``):

* *exact* (0): the unit means ``mu [R, d]`` and ``kappa [R]`` in float32, as the planner held them
  (``R × d × 4`` bytes: 197 MB on a 32,000-node city level).
* *sketch* (``r > 0``, the default): every mean projected on an ``r``-dimensional basis fitted to a
  sample of the rows (``basis [d, r]``), stored as int8 with a per-row scale (``codes [R, r]``,
  ``scale [R]``, fp16), with each row's residual norm (``resid [R]``, fp16 rounded up) and κ at the
  rows of heading 0 (``kappa0 [K + S]``): ``r + 4`` bytes a row and 4 a coarse point. A query scans all rows at once
  (``ŝ = scale · codes · basisᵀz``); each approximation is off by at most
  ``w = resid·‖z⊥‖ + scale/2·‖basisᵀz‖₁`` (``z⊥``: the goal's part outside the basis). The rows
  that may hold the best scores (upper bound ``ŝ + w`` at least the m-th best lower bound ``ŝ − w``)
  are then re-ranked with the exact rows, so the best rows, their κ and poses are those of the
  exact form; a check of the caller's (the planner's top-k) says whether enough rows were exact,
  else ``m`` grows (:meth:`CoarseIndex.scores`). The bulk of the scores (the "not on this map"
  confidence's quantiles, ``node_scores``) are the sketch's.

  The exact rows are the field's means stored in fp16 (``rows [R, d]``, the bundle's precision for
  every stored vector) and ``rows_kappa [R]``, kept in the same cache file but never mapped: the
  re-rank reads its few hundred rows from the file (:class:`lamp_core.coarse_cache.FileRows`), so they
  cost no resident memory (the kernel's page cache holds the rows read, shared and reclaimable). The
  sketch is fitted to those fp16 rows, so its bounds hold for them. Where no cache file can be written
  (``how == "memory"``) the rows are not kept and the re-rank evaluates the field at the rows instead
  (the same means up to fp16 rounding).

  Rows whose ``(codes, scale, resid)`` are the same bytes are stored once: ``codes``, ``scale`` and
  ``resid`` hold the ``U`` distinct ones and ``row_of [R]`` the distinct row of every row (uint16 when
  ``U < 65536``). The cameras of one robot pose turned to the rig's headings are the same poses, so a
  city level's 133,280 rows have ~40,500 distinct sketches. The scan runs over the distinct rows and
  gathers; every row's approximation and bound are the same numbers as without the sharing.

Both forms are a :mod:`lamp_core.coarse_cache` file beside the bundle, mapped read-only (one copy in
the page cache for every worker), keyed by the field's weights, the graph and these settings.

A mixture field (``components C > 1``) would make every row C rows (its components' directions):
``C × R × (r + 8)`` bytes sketched instead of ``C × R × d × 4``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field as dc_field
from typing import Any, Callable

import numpy as np
import torch

from . import coarse_cache
from .coarse import support_geometry, turned
from .fine import _np_qmul, _np_yaw_quat
from .geometry import canonicalize_quat

FORMAT = "lamp-coarse/3"
"""Part of every index key: a change of how the index is computed changes this."""
SAMPLE_ROWS = 16384
"""Rows (seeded sample) the sketch's basis is fitted to."""
CHUNK_NODES = 4096
"""Nodes per field pass while the index is built (bounds the build's memory)."""
SCAN_ROWS = 16384
"""Rows per block of the sketch scan (the int8 block converted to float32 stays in cache)."""
RERANK_ROWS = 32
"""Rows of the sketch's best re-ranked exactly per goal, first (``CoarseIndex.scores``)."""
RERANK_MOST = 256
"""At most this many rows a goal are re-ranked."""
LAZY = ("rows", "rows_kappa")
"""The sketch's exact rows: in the cache file, read when re-ranked, never mapped (module docstring)."""
SIGMAS = 2.0
"""Re-ranking goes on while a row left out could beat the caller's least pick by this many of the
sketch's standard deviations (:meth:`CoarseIndex.spread`; the largest error seen on the small site's
320,000 row-goal pairs at r = 32 was 3.3 of them). Tuned on campus seed 0 (280 queries, r = 32,
benchmarks/results/coarse_memory_campus.md): 4σ / at most 1024 rows kept every goal and all but 3
candidate lists of the exact form at 39.5 ms CPU a query (exact 12.8 ms); 2σ / 256 rows kept every
goal (SR 0.575 = exact), 14 candidate lists differ, 23.2 ms; 1σ / 128 rows moved 3 goals (SR 0.5625)."""


@dataclass
class Scores:
    """The coarse scores of one batch of goals: ``HS [K, H, B]``, ``SS [S, H, B]`` (exact at the rows
    re-ranked, the sketch's elsewhere) and what the re-rank learnt about those rows."""
    HS: np.ndarray
    SS: np.ndarray
    exact_kappa: list[dict[int, float]]
    """Per goal: κ of each re-ranked row."""
    reranked: list[int]
    """Per goal: rows scored by the exact field (0 in the exact form)."""
    certified: list[bool]
    """Per goal: whether the caller's check held (the best rows are exact); always True when exact."""
    index: "CoarseIndex" = dc_field(repr=False)

    def kappa(self, b: int, row: int) -> float:
        """κ of ``row`` for goal ``b`` (exact: the index's; sketch: the re-rank's or the field's)."""
        if self.index.mode == "exact":
            return float(self.index.kappa[row])
        k = self.exact_kappa[b].get(row)
        return float(k) if k is not None else self.index.row_kappa(row)


class CoarseIndex:
    """One level's coarse rows in the exact (``mu``, ``kappa``) or the sketch form (``basis``, ``codes``,
    ``scale``, ``resid``, ``kappa0``); see the module docstring."""

    mu: np.ndarray
    kappa: np.ndarray
    basis: np.ndarray
    codes: np.ndarray
    row_of: np.ndarray
    scale: np.ndarray
    resid: np.ndarray
    kappa0: np.ndarray

    def __init__(self, arrays: dict[str, np.ndarray], *, field: Any, node_poses: np.ndarray,
                 sup_pos: np.ndarray, sup_edge: np.ndarray, sup_arc: np.ndarray, sup_node: np.ndarray,
                 offsets: np.ndarray, dim: int, how: str, key: str):
        self.field = field
        self.offsets = np.asarray(offsets, dtype=np.float64)
        self.H = len(self.offsets)
        self.K = len(node_poses)
        self.node_poses = node_poses  # the graph's [K, 7] (a view, not a copy)
        self.sup_pos, self.sup_edge, self.sup_arc = sup_pos, sup_edge, sup_arc
        self.sup_node = sup_node  # [S] int32: the first node of each support point's edge (its orientation's)
        self.S = len(sup_pos)
        self.R = (self.K + self.S) * self.H
        self.dim = int(dim)
        self.how = how
        """``"mapped"`` / ``"built"`` (a cache file, shared) or ``"memory"`` (this process's own)."""
        self.key = key
        self.mode = "sketch" if "codes" in arrays else "exact"
        self.rows: Any = None
        """The sketch's exact rows ``[R, d]`` fp16 (a :class:`~lamp_core.coarse_cache.FileRows`) or None."""
        self.rows_kappa: Any = None
        for k, a in arrays.items():
            setattr(self, k, a)
        if self.mode == "sketch":
            self.kappa0 = arrays["kappa0"]
            u = len(self.codes)
            if not (len(self.scale) == len(self.resid) == u) or len(self.row_of) != self.R or \
                    (self.R and int(self.row_of.max()) >= u):
                raise ValueError(f"coarse index {key[:12]}: {u} distinct sketch rows do not match its row map")

    # ------------------------------------------------------------------ build
    @classmethod
    def build(cls, field: Any, graph: Any, offsets: np.ndarray, support_m: float, sketch_dims: int,
              cache_dir: Any = None, node_mu: np.ndarray | None = None,
              node_kappa: np.ndarray | None = None) -> "CoarseIndex":
        """The index of ``graph``'s nodes (and support points every ``support_m`` m) at ``offsets``,
        from the cache file in ``cache_dir`` when valid (else built and written there)."""
        offsets = np.asarray(offsets, dtype=np.float64)
        sup_pos, sup_edge, sup_arc = support_geometry(graph, support_m)
        sup_node = np.asarray(graph.edges[sup_edge, 0], dtype=np.int32).reshape(-1)
        K, S, H, d = graph.num_nodes, len(sup_pos), len(offsets), field_dim(field, graph.poses)
        R = (K + S) * H
        r = int(min(sketch_dims, d)) if sketch_dims else 0
        given = node_mu is not None
        key = coarse_cache.content_key(FORMAT, r, offsets, float(support_m), np.asarray(graph.poses),
                                       np.asarray(graph.edges), *[np.asarray(p) for p in graph.polylines],
                                       *[t.detach().cpu().numpy() for t in field.state_dict().values()],
                                       *([np.asarray(node_mu), np.asarray(node_kappa)] if given else []))
        expect: coarse_cache.Expect
        if r:
            expect = {"basis": ("<f4", (d, r)), "codes": ("|i1", (-1, r)), "scale": ("<f2", (-1,)),
                      "resid": ("<f2", (-1,)), "row_of": (("<u2", "<i4"), (R,)), "kappa0": ("<f4", (K + S,)),
                      "rows": ("<f2", (R, d)), "rows_kappa": ("<f4", (R,))}
        else:
            expect = {"mu": ("<f4", (R, d)), "kappa": ("<f4", (R,))}
        base_s = np.concatenate([sup_pos, graph.poses[sup_node, 3:]], 1) if S else np.zeros((0, 7))

        def make() -> dict[str, np.ndarray]:
            if not r:
                return _exact_arrays(field, graph.poses, base_s, offsets, node_mu, node_kappa)
            return _sketch_arrays(field, graph.poses, base_s, offsets, r, node_mu, node_kappa)

        arrays, how = coarse_cache.load_or_build(cache_dir, "coarse", key, expect, make, lazy=LAZY)
        if how == "memory":  # no file to read them from: not held (the re-rank evaluates the field)
            arrays = {k: v for k, v in arrays.items() if k not in LAZY}
        return cls(arrays, field=field, node_poses=graph.poses, sup_pos=sup_pos, sup_edge=sup_edge,
                   sup_arc=sup_arc, sup_node=sup_node, offsets=offsets, dim=d, how=how, key=key)

    # ------------------------------------------------------------------ rows
    def row_poses(self, rows: np.ndarray) -> np.ndarray:
        """Poses ``[n, 7]`` of ``rows``: the node's (or support point's) pose turned by its heading,
        the values :func:`lamp_core.coarse.turned` gives (the same element-wise products)."""
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        p, h = rows // self.H, rows % self.H
        node = p < self.K
        base = np.zeros((len(rows), 7))
        base[node] = self.node_poses[p[node]]
        j = p[~node] - self.K
        base[~node] = np.concatenate([self.sup_pos[j], self.node_poses[self.sup_node[j], 3:]], 1)
        out = base.copy()
        out[:, 3:] = canonicalize_quat(_np_qmul(_np_yaw_quat(self.offsets[h]), base[:, 3:]))
        return out

    def node_heading_poses(self) -> np.ndarray:
        """``[K, H, 7]``: every node at every heading (computed; for callers that need them all)."""
        return turned(np.asarray(self.node_poses, dtype=np.float64), self.offsets)

    def support_poses(self) -> np.ndarray:
        """``[S, H, 7]``: every support point at every heading (computed)."""
        return turned(np.concatenate([self.sup_pos, self.node_poses[self.sup_node, 3:]], 1), self.offsets) if self.S \
            else np.zeros((0, self.H, 7))

    def row_kappa(self, row: int) -> float:
        """κ of one row: the index's (exact form; heading 0 of the sketch) or the field's there."""
        if self.mode == "exact":
            return float(self.kappa[row])
        p, h = divmod(int(row), self.H)
        if h == 0:
            return float(self.kappa0[p])
        if self.rows_kappa is not None:
            return float(coarse_cache.take(self.rows_kappa, np.array([row]))[0])
        return float(self.field.predict(self.row_poses(np.array([row])))[1][0])

    @property
    def node_kappa(self) -> np.ndarray:
        """κ at every node's stored pose ``[K]``."""
        if self.mode == "exact":
            return self.kappa[: self.K * self.H: self.H]
        return self.kappa0[: self.K]

    # ------------------------------------------------------------------ scores
    def approx(self, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Scores of unit goals ``Z [d, B]`` at every row ``[R, B]`` and their error bounds (None: exact)."""
        if self.mode == "exact":
            return self.mu @ Z, None
        # One goal at a time (a matrix-vector product each): its scores are the same batched or alone.
        W = np.stack([self.basis.T @ Z[:, b] for b in range(Z.shape[1])], 1).astype(np.float32)  # [r, B]
        U = len(self.codes)
        out = np.empty((U, Z.shape[1]), dtype=np.float32)
        codes = as_tensor(self.codes)
        for a in range(0, U, SCAN_ROWS):  # torch converts int8 blocks to float32 ~10x faster than numpy
            block = codes[a:a + SCAN_ROWS].float()
            for b in range(W.shape[1]):
                out[a:a + SCAN_ROWS, b] = (block @ torch.from_numpy(W[:, b].copy())).numpy()
        scale, resid = _f32(self.scale), _f32(self.resid)
        out *= scale[:, None]
        zperp = np.sqrt(np.maximum(0.0, 1.0 - (W * W).sum(0)))  # [B]
        width = resid[:, None] * zperp[None] + (0.5 * scale)[:, None] * np.abs(W).sum(0)[None]
        at = self.row_of
        return out[at], width[at]  # every row its distinct row's numbers

    def spread(self, Z: np.ndarray) -> np.ndarray:
        """The sketch's typical error ``[R, B]`` (one standard deviation) for unit goals ``Z [d, B]``: the
        residual's part along the goal as if its direction were random among the ``d − r`` left out,
        and the rounding's as ``r`` uniform errors (``scale/√12`` each)."""
        W = np.stack([self.basis.T @ Z[:, b] for b in range(Z.shape[1])], 1)  # per goal, as in approx
        zperp = np.sqrt(np.maximum(0.0, 1.0 - (W * W).sum(0)))
        r = self.basis.shape[1]
        s = (_f32(self.resid)[:, None] * (zperp / np.sqrt(max(1, self.dim - r)))[None]
             + (_f32(self.scale) / np.sqrt(12.0))[:, None] * np.linalg.norm(W, axis=0)[None])
        return s[self.row_of]

    def exact(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The field at ``rows``: ``(mu [n, d], kappa [n])``."""
        if self.mode == "exact":
            return np.asarray(self.mu[rows]), np.asarray(self.kappa[rows])
        if self.rows is not None:
            return (_f32(coarse_cache.take(self.rows, rows)),
                    np.asarray(coarse_cache.take(self.rows_kappa, rows), dtype=np.float32))
        return self.field.predict(self.row_poses(rows))

    def scores(self, Z: np.ndarray, check: Callable[[int, np.ndarray, np.ndarray, np.ndarray], float | None] | None = None,
               first: int | None = None, most: int | None = None) -> Scores:
        """The coarse scores of unit goals ``Z [d, B]`` (see the module docstring).

        Sketch: per goal the ``m`` best rows by the sketch (``m = first`` first) are re-ranked with the
        field, in one pass for the batch; then ``check(b, hs [K, H], ss [S, H], exact [R] bool)`` (the
        caller's) gives the least score among its picks when every pick was re-ranked, else None: ``m``
        grows 4× (at most ``most``). A goal is *certified* when no row left out can beat that score
        even at its error bound (then its picks are provably the exact form's)."""
        first = RERANK_ROWS if first is None else first
        most = RERANK_MOST if most is None else most
        B = Z.shape[1]
        K, H, S = self.K, self.H, self.S
        A, width = self.approx(Z)
        spread = np.zeros_like(A) if width is None else SIGMAS * self.spread(Z)
        cert = [True] * B
        kap: list[dict[int, float]] = [{} for _ in range(B)]
        done = [0] * B
        if width is not None:
            todo, m = list(range(B)), first
            # Per goal, not shared across the batch: a goal's field pass then has the same rows in the
            # same order batched or alone, so its answer is bit for bit the same either way.
            fetched = [np.zeros(0, dtype=np.int64) for _ in range(B)]  # rows of each goal scored exactly so far
            approx = A.copy()
            while todo:
                mm = min(m, self.R)
                nxt = []
                for b in todo:
                    if mm < self.R:  # the mm best and every row tied with the last of them
                        t = np.partition(approx[:, b], self.R - mm)[self.R - mm]
                        rows = np.flatnonzero(approx[:, b] >= t)
                    else:
                        rows = np.arange(self.R)
                    # A round's rows hold the last round's (the same ranking, more of it): only the new
                    # ones are read and scored.
                    new = rows[~np.isin(rows, fetched[b], assume_unique=True)]
                    if len(new):
                        mu, kp = self.exact(new)
                        A[new, b] = mu @ Z[:, b]
                        kap[b].update(zip(new.tolist(), np.asarray(kp, dtype=np.float64).tolist()))
                        fetched[b] = np.concatenate([fetched[b], new])
                    done[b] = len(rows)
                    exact = np.zeros(self.R, bool)
                    exact[rows] = True
                    hs, ss = A[: K * H, b].reshape(K, H), A[K * H:, b].reshape(S, H)
                    t = -np.inf if check is None else check(b, hs, ss, exact)
                    likely = np.where(exact, -np.inf, approx[:, b] + spread[:, b]).max(initial=-np.inf)
                    if (t is None or likely >= t) and mm < min(most, self.R):
                        nxt.append(b)
                        continue
                    upper = np.where(exact, -np.inf, approx[:, b] + width[:, b])
                    cert[b] = t is not None and bool(upper.max(initial=-np.inf) < t)
                todo, m = nxt, m * 4
        HS = A[: K * H].reshape(K, H, B)
        SS = A[K * H:].reshape(S, H, B)
        return Scores(HS, SS, kap, done, cert, self)

    def nbytes(self) -> int:
        """Bytes of the index's arrays held or mapped (not the exact rows read from the file)."""
        names = ("basis", "codes", "scale", "resid", "row_of", "kappa0") if self.mode == "sketch" else ("mu", "kappa")
        return int(sum(getattr(self, n).nbytes for n in names))

    def disk_nbytes(self) -> int:
        """Bytes of the exact rows left in the cache file and read on re-rank (0: none)."""
        return int(sum(a.nbytes_on_disk for a in (self.rows, self.rows_kappa) if isinstance(a, coarse_cache.FileRows)))


def as_tensor(a: np.ndarray) -> torch.Tensor:
    """A torch view of ``a`` (no copy; a read-only mapped array too: it is only read)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "the given NumPy array is not writable"
        return torch.from_numpy(a)


def _f32(a: np.ndarray) -> np.ndarray:
    """``a`` (fp16) as float32, converted by torch (numpy's conversion is ~20x slower)."""
    return as_tensor(a).float().numpy()


def field_dim(field: Any, poses: np.ndarray) -> int:
    """The field's output dimension (its config's, else that of one prediction)."""
    d = getattr(getattr(field, "cfg", None), "dim", None)
    return int(d) if d is not None else int(field.predict(np.asarray(poses[:1]))[0].shape[1])


def _fp16_up(x: np.ndarray) -> np.ndarray:
    """``x`` (positive) as float16, rounded up (never below ``x``)."""
    h = np.asarray(x, dtype=np.float64).astype(np.float16)
    low = h.astype(np.float64) < x
    h[low] = np.nextafter(h[low], np.float16(np.inf))
    return h


def _rows_of_chunk(node_poses: np.ndarray, base_s: np.ndarray, offsets: np.ndarray, a: int, b: int, K: int) -> np.ndarray:
    """Poses of the rows of coarse points ``a..b`` (nodes ``< K``, then support points) ``[(b-a)·H, 7]``."""
    parts = []
    if a < K:
        parts.append(turned(np.asarray(node_poses[a:min(b, K)], dtype=np.float64), offsets))
    if b > K:
        parts.append(turned(base_s[max(a, K) - K: b - K], offsets))
    return np.concatenate(parts).reshape(-1, 7)


def _exact_arrays(field, node_poses, base_s, offsets, node_mu, node_kappa) -> dict[str, np.ndarray]:
    """The exact form, computed as the planner always did: the nodes at every heading, heading 0 the
    node's stored pose (``node_mu``/``node_kappa`` when given), then the support points."""
    K, H, d = len(node_poses), len(offsets), field_dim(field, node_poses)
    hp = turned(np.asarray(node_poses, dtype=np.float64), offsets)
    if node_mu is None:
        node_mu, node_kappa = field.predict(np.asarray(node_poses))
    if H > 1:
        mu_h, k_h = field.predict(hp.reshape(-1, 7))
        mu_h, k_h = mu_h.reshape(K, H, d), k_h.reshape(K, H)
        mu_h[:, 0], k_h[:, 0] = node_mu, node_kappa
    else:
        mu_h, k_h = np.asarray(node_mu, np.float32)[:, None], np.asarray(node_kappa, np.float32)[:, None]
    mu, kappa = [mu_h.reshape(-1, d)], [k_h.reshape(-1)]
    if len(base_s):
        ms, ks = field.predict(turned(base_s, offsets).reshape(-1, 7))
        mu.append(ms)
        kappa.append(ks)
    return {"mu": np.ascontiguousarray(np.concatenate(mu), dtype=np.float32),
            "kappa": np.ascontiguousarray(np.concatenate(kappa), dtype=np.float32)}


def _sketch_arrays(field, node_poses, base_s, offsets, r, node_mu, node_kappa) -> dict[str, np.ndarray]:
    """The sketch form, built in chunks of :data:`CHUNK_NODES` coarse points (never all means at once)."""
    K, H, d = len(node_poses), len(offsets), field_dim(field, node_poses)
    P = K + len(base_s)
    R = P * H
    rng = np.random.default_rng(0)
    pick = np.sort(rng.choice(P, min(P, max(1, SAMPLE_ROWS // H)), replace=False))
    sample = []
    for a in range(0, len(pick), CHUNK_NODES):
        pts = pick[a:a + CHUNK_NODES]
        poses = np.concatenate([_rows_of_chunk(node_poses, base_s, offsets, int(i), int(i) + 1, K) for i in pts])
        sample.append(field.predict(poses)[0])
    X = np.concatenate(sample).astype(np.float64)
    _, _, vt = np.linalg.svd(X, full_matrices=False)
    basis = np.zeros((d, r), np.float32)  # [d, r], orthonormal columns (zero past the sample's rank)
    basis[:, :min(r, len(vt))] = vt[:r].T
    codes = np.zeros((R, r), np.int8)
    scale, resid = np.zeros(R, np.float16), np.zeros(R, np.float16)
    kappa0 = np.zeros(P, np.float32)
    rows, rows_kappa = np.zeros((R, d), np.float16), np.zeros(R, np.float32)
    for a in range(0, P, CHUNK_NODES):
        b = min(P, a + CHUNK_NODES)
        mu, kp = field.predict(_rows_of_chunk(node_poses, base_s, offsets, a, b, K))
        if a < K and node_mu is not None:  # heading 0 of a node: its stored pose's output, as given
            n = min(b, K) - a
            mu.reshape(-1, H, d)[:n, 0] = node_mu[a:a + n]
            kp.reshape(-1, H)[:n, 0] = node_kappa[a:a + n]
        sl = slice(a * H, b * H)
        rows[sl], rows_kappa[sl] = mu, kp
        mu = rows[sl].astype(np.float32)  # the exact rows as stored: the sketch and its bounds are theirs
        c = mu @ basis  # [n, r]
        res = np.linalg.norm(mu.astype(np.float64) - c.astype(np.float64) @ basis.T.astype(np.float64), axis=1)
        s = _fp16_up(np.maximum(np.abs(c).max(1), 1e-6) / 127.0)  # the scale as stored (fp16, rounded up)
        q = np.clip(np.rint(c / s.astype(np.float32)[:, None]), -127, 127)  # |c - q·s| <= s/2 per coordinate
        codes[sl], scale[sl] = q.astype(np.int8), s
        resid[sl] = _fp16_up(res * (1 + 1e-4) + 1e-6)  # rounded up: the bound stays a bound
        kappa0[a:b] = kp.reshape(-1, H)[:, 0]
    codes, scale, resid, row_of = _distinct(codes, scale, resid)
    return {"basis": basis, "codes": codes, "scale": scale, "resid": resid, "row_of": row_of, "kappa0": kappa0,
            "rows": rows, "rows_kappa": rows_kappa}


def _distinct(codes: np.ndarray, scale: np.ndarray, resid: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The distinct ``(codes, scale, resid)`` rows, in order of first appearance, and the distinct row
    of every row (``row_of [R]``, uint16 when fewer than 65,536 are distinct, else int32)."""
    R = len(codes)
    if not R:
        return codes, scale, resid, np.zeros(0, np.uint16)
    raw = np.concatenate([codes.view(np.uint8), scale.view(np.uint8).reshape(R, 2),
                          resid.view(np.uint8).reshape(R, 2)], 1)
    keys = np.ascontiguousarray(raw).view(np.dtype((np.void, raw.shape[1]))).reshape(-1)
    _, first, inv = np.unique(keys, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")  # distinct rows by first appearance (a stable layout)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    keep = first[order]
    row_of = rank[inv.reshape(-1)].astype(np.uint16 if len(keep) < 2**16 else np.int32)
    return (np.ascontiguousarray(codes[keep]), np.ascontiguousarray(scale[keep]),
            np.ascontiguousarray(resid[keep]), row_of)
