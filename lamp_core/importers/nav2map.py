"""Nav2 maps as a level's floor plan: ``lamp import nav2-map map.yaml --site S --level L``.

A Nav2 ``map_server`` map (``map.yaml`` + PGM/PNG; see :mod:`lamp_core.floorplan` for how
its pixels, resolution, origin and thresholds are read) is attached to one level, either

- to a **capture** (``--capture DIR``): written next to it as ``map.yaml`` + ``map.pgm``
  (as the simulator does), so ``lamp build`` stores it in the bundle; or
- to a built **bundle** (``--bundle DIR``): written into it as ``floorplan.yaml`` +
  ``floorplan.pgm`` with ``bundle.json``'s hashes updated (atomically).

The service takes the same files through ``PUT /v1/admin/maps/{site}/{level}/floorplan``.
``--site`` and ``--level`` must match the capture's or bundle's: a plan for the wrong
floor is refused, not attached.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from ..errors import LampError
from ..floorplan import FloorPlan, FloorPlanError, read_nav2_map, write_nav2_map


def _check_level(kind: str, path: Path, meta: dict, site: str | None, level: str | None) -> None:
    for key, want in (("site", site), ("level", level)):
        if want is not None and str(meta.get(key)) != want:
            raise FloorPlanError(f"{path} is a {kind} of {meta.get('site')}/{meta.get('level')}, "
                                 f"not of --site {site} --level {level}")


def import_nav2_map(yaml_path: str | os.PathLike, *, site: str | None = None, level: str | None = None,
                    capture: str | os.PathLike | None = None, bundle: str | os.PathLike | None = None,
                    image: str | os.PathLike | None = None) -> tuple[FloorPlan, Path]:
    """Read the Nav2 map and attach it to exactly one of ``capture`` or ``bundle``; returns the
    plan and the directory it was written to."""
    if (capture is None) == (bundle is None):
        raise LampError("name exactly one target: a capture directory or a bundle directory",
                        code="BAD_REQUEST")
    plan = read_nav2_map(yaml_path, image)
    if capture is not None:
        root = Path(capture)
        meta_path = root / "capture.json"
        if not meta_path.is_file():
            raise FloorPlanError(f"{root} is not a capture directory (no capture.json)")
        _check_level("capture", root, json.loads(meta_path.read_text()), site, level)
        write_nav2_map(plan, root)
        return plan, root
    from ..bundle import attach_floorplan, read_meta

    root = Path(bundle)  # type: ignore[arg-type]
    _check_level("bundle", root, read_meta(root), site, level)
    attach_floorplan(root, plan)
    return plan, root


def add_nav2_parser(fmts) -> None:
    """``nav2-map`` under ``lamp import``."""
    p = fmts.add_parser("nav2-map", help="a Nav2 map (map.yaml + PGM/PNG) as a level's floor plan",
                        description=__doc__, formatter_class=__import__("argparse").RawDescriptionHelpFormatter)
    p.add_argument("src", type=Path, help="the Nav2 map YAML (image, resolution, origin, thresholds)")
    p.add_argument("--site", required=True, help="site the plan belongs to (checked against the target)")
    p.add_argument("--level", required=True, help="level name, e.g. L1 (checked against the target)")
    t = p.add_mutually_exclusive_group(required=True)
    t.add_argument("--capture", type=Path, metavar="DIR", help="capture directory: the next build stores the plan")
    t.add_argument("--bundle", type=Path, metavar="DIR", help="built bundle directory: add the plan to it")
    p.add_argument("--image", type=Path, default=None, help="occupancy image (default: the YAML's 'image')")
    p.set_defaults(func=run_nav2_import)


def run_nav2_import(args) -> int:
    plan, root = import_nav2_map(args.src, site=args.site, level=args.level, capture=args.capture,
                                 bundle=args.bundle, image=args.image)
    print(json.dumps({"site": args.site, "level": args.level, "target": str(root),
                      "floorplan": plan.to_meta()}, indent=2))
    return 0
