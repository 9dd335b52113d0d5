"""The embedded demo: a simulated site built once, cached in the data dir, served by default.

On a start with no map in the database, the ``LAMP_DEMO_PRESET`` site (``tiny``, ``small``
or ``campus``) is simulated with :func:`lamp_core.sim.write_sim` — a **simulated sensor**
(a "semantic camera" mixing text embeddings of what is visible), not real images — and
built with :func:`lamp_core.build.build_map`. This runs in a background thread after the
server has bound its port; ``/readyz`` answers 503 until the demo is imported. The built
bundles are cached under ``<data_dir>/demo/<preset>-seed<seed>/`` so the next start (even
with a fresh database) only re-imports them.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from lamp_core.fsio import replace_dir, staging_dir

log = logging.getLogger("lamp.demo")

MARKER = "demo.json"


@dataclass(frozen=True)
class DemoSite:
    """What the demo produced: its bundles and a query that works on it (for /docs examples)."""

    site_id: str
    bundles: list[Path]
    example: dict[str, Any]
    site_file: Path | None = None
    """The site file of a multi-level preset (``building``: lifts and stairs), imported after the maps."""


def demo_cache_dir(data_dir: Path, preset: str, seed: int) -> Path:
    return Path(data_dir) / "demo" / f"{preset}-seed{seed}"


def _example_from(truth: dict | None, site: str, level: str, lamp_poses=None) -> dict[str, Any]:
    text = "a red fire hydrant"
    start = None
    if truth:
        for obj in truth.get("objects", []):
            qs = obj.get("queries") or []
            if qs:
                text = str(qs[0])
                break
        starts = truth.get("starts") or []
        if starts:
            x, y, z, yaw = (list(starts[0]) + [0.0] * 4)[:4]
            start = {"position": {"x": float(x), "y": float(y), "z": float(z)}, "yaw": float(yaw)}
    if start is None and lamp_poses is not None and len(lamp_poses):
        p = lamp_poses[0]
        start = {"position": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}, "yaw": 0.0}
    if start is None:
        start = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "yaw": 0.0}
    return {"site_id": site, "goal": {"text": text}, "start": {"level_name": level, **start},
            "options": {"top_k": 3}}


def load_cached(cache: Path) -> DemoSite | None:
    """The cached demo at ``cache`` if it is complete, else None."""
    marker = cache / MARKER
    if not marker.is_file():
        return None
    try:
        info = json.loads(marker.read_text())
        bundles = [cache / b for b in info["bundles"]]
        if not bundles or not all((b / "bundle.json").is_file() for b in bundles):
            return None
        site_file = cache / "sim" / "site.yaml"
        return DemoSite(site_id=info["site_id"], bundles=bundles, example=info.get("example", {}),
                        site_file=site_file if site_file.is_file() else None)
    except (json.JSONDecodeError, KeyError, TypeError):
        return None


def write_marker(cache: Path, *, preset: str, seed: int, site_id: str, bundles: list[str], example: dict,
                 build_seconds: float = 0.0) -> None:
    """Write ``demo.json``: the marker of a complete demo cache (bundle paths relative to ``cache``)."""
    info = {"preset": preset, "seed": seed, "site_id": site_id, "bundles": bundles, "example": example,
            "simulated": True, "build_seconds": round(build_seconds, 1)}
    (Path(cache) / MARKER).write_text(json.dumps(info, indent=2))


def example_query(truth: dict | None, site: str, level: str) -> dict[str, Any]:
    """A query that works on a simulated site: its first ground-truth phrasing and start."""
    return _example_from(truth, site, level)


SIM_SHARE = 0.05
"""Fraction of the demo build's progress given to simulating the site (training takes the rest)."""


def build_demo(data_dir: Path, preset: str, seed: int = 0, *, device: str = "cpu",
               progress: Callable[[str], None] | None = None,
               on_stage: Callable[[str, float], None] | None = None) -> DemoSite:
    """Simulate and build the demo site once; reuse the cached build when present.

    ``progress(message)`` hears what happens; ``on_stage(stage, fraction)`` the stage
    (``simulating``, ``building L1: training``, ...) and the fraction of the whole build done."""
    from lamp_core.build import BuildConfig, build_map
    from lamp_core.capture import read_capture
    from lamp_core.sim import write_sim

    say = progress or (lambda msg: log.info("demo: %s", msg))
    stage = on_stage or (lambda name, fraction: None)
    cache = demo_cache_dir(data_dir, preset, seed)
    cached = load_cached(cache)
    if cached is not None:
        say(f"reusing the cached '{preset}' demo site in {cache}")
        return cached
    with staging_dir(cache) as work:  # locked while building: crash clean-up leaves it alone
        t0 = time.perf_counter()
        say(f"simulating the '{preset}' site (simulated sensor, seed {seed}) in {cache}")
        stage("simulating the site", 0.0)
        sim_out = Path(write_sim(work / "sim", preset=preset, seed=seed))
        captures = sorted({p.parent for p in sim_out.rglob("capture.json")}) or [sim_out]
        bundles, example, site_id = [], {}, None
        cfg = BuildConfig.preset(preset)
        for i, cap_dir in enumerate(captures):
            cap = read_capture(cap_dir)
            site_id = cap.site
            say(f"building level {cap.level} ({len(cap)} poses, {i + 1}/{len(captures)}); "
                f"training the field takes a while for '{preset}'")
            t1 = time.perf_counter()
            def level_progress(name: str, f: float, i=i, n=len(captures), level=cap.level) -> None:
                stage(f"building {level}: {name}", SIM_SHARE + (1 - SIM_SHARE) * (i + f) / n)

            out, _report = build_map(cap, cfg, work / "bundles" / cap.level, progress=False, device=device,
                                     on_progress=level_progress)
            say(f"level {cap.level} built in {time.perf_counter() - t1:.0f} s")
            bundles.append(Path(out).relative_to(work).as_posix())
            if not example:
                truth_p = next((p for p in (cap_dir / "truth.json", sim_out / "truth.json") if p.is_file()), None)
                truth = json.loads(truth_p.read_text()) if truth_p else None
                example = _example_from(truth, cap.site, cap.level)
        write_marker(work, preset=preset, seed=seed, site_id=site_id, bundles=bundles, example=example,
                     build_seconds=time.perf_counter() - t0)
        replace_dir(work, cache)
    say(f"'{preset}' demo site built in {time.perf_counter() - t0:.0f} s")
    return load_cached(cache)  # type: ignore[return-value]
