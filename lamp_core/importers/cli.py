"""``lamp import FORMAT SRC --out CAPTURE_DIR ...``: the importers on the command line.

Wire into another argparse program with :func:`add_import_subparser` (it sets
``func=run_import`` on the parsed namespace). Standalone::

    python -m lamp_core.importers.cli nerfstudio data/transforms.json --out captures/l1
    python -m lamp_core.importers.cli import colmap sparse/0 --out captures/l1   # same
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from ..errors import LampError
from .common import DEFAULT_ENCODER

log = logging.getLogger(__name__)


def _common(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("capture")
    g.add_argument("--out", required=True, type=Path, help="capture directory to write (lamp-capture/1)")
    g.add_argument("--site", default=None, help="site name (default: the --out directory's name)")
    g.add_argument("--level", default="L1", help="level (floor) name, e.g. L1, B1 (default: L1)")
    g.add_argument("--elevation", type=float, default=0.0, help="level elevation in metres (default 0)")
    g.add_argument("--frame-id", default=None, help="name of the world frame recorded in capture.json "
                                                     "(default: map; for bags the --map-frame)")
    g.add_argument("--encoder", default=DEFAULT_ENCODER,
                   help=f"encoder id that will embed the images (default {DEFAULT_ENCODER})")
    g.add_argument("--align", type=Path, default=None, metavar="POINTS.csv",
                   help="similarity-align all poses to the map frame with >= 3 correspondences "
                        "(columns src_x,src_y,src_z,dst_x,dst_y,dst_z)")
    g.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    e = p.add_argument_group("embedding (optional)")
    e.add_argument("--embed", action="store_true",
                   help="compute the image embeddings now (resumable) and write embeddings.npy")
    e.add_argument("--clip-checkpoint", default=None, metavar="FILE",
                   help="open_clip weights file (.safetensors preferred), also $LAMP_CLIP_CHECKPOINT")
    e.add_argument("--device", default="auto", help="cpu, cuda, cuda:N or auto (default auto)")
    e.add_argument("--batch-size", type=int, default=32, help="images per encoder batch (default 32)")


def add_import_subparser(subparsers) -> argparse.ArgumentParser:
    """Add ``import`` with one sub-command per format to an argparse ``subparsers``."""
    imp = subparsers.add_parser("import", help="convert a pose dataset (nerfstudio, COLMAP, TUM, ROS bag) "
                                               "into a capture", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    fmts = imp.add_subparsers(dest="import_format", metavar="FORMAT", required=True)

    p = fmts.add_parser("nerfstudio", help="nerfstudio transforms.json (camera->world, OpenGL axes)")
    p.add_argument("src", type=Path, help="transforms.json or its directory")
    p.add_argument("--undo-applied-transform", action="store_true",
                   help="map poses back to the original (COLMAP) world with the inverse of applied_transform "
                        "(default: keep the transforms.json world)")
    _common(p)

    p = fmts.add_parser("colmap", help="COLMAP sparse model, text or binary (world->camera, qw first)")
    p.add_argument("src", type=Path, help="model directory (with images.bin or images.txt), e.g. sparse/0")
    p.add_argument("--images", type=Path, default=None, metavar="DIR",
                   help="image directory the model's names are relative to (default: images/ next to the model, "
                        "its parent or grandparent)")
    _common(p)

    p = fmts.add_parser("tum", help="TUM trajectory 'timestamp tx ty tz qx qy qz qw' + images")
    p.add_argument("src", type=Path, help="trajectory file")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--images", type=Path, default=None, metavar="DIR",
                     help="directory of images named by timestamp (e.g. 1305031102.175304.png)")
    src.add_argument("--rgb-list", type=Path, default=None, metavar="rgb.txt",
                     help="list of 'timestamp filename' lines (TUM RGB-D rgb.txt)")
    p.add_argument("--axes", required=True, choices=["opencv", "rep103"],
                   help="axes of the trajectory's sensor frame: opencv (camera poses) or rep103 (body x forward, "
                        "z up: the optical frame is appended)")
    p.add_argument("--max-dt", type=float, default=0.02,
                   help="largest allowed time (s) between an image and the nearest trajectory pose (default 0.02)")
    p.add_argument("--every", type=int, default=1, help="keep every N-th image (default 1)")
    _common(p)

    p = fmts.add_parser("rosbag", help="ROS 1 .bag or ROS 2 bag directory (images + /tf or odometry)")
    p.add_argument("src", type=Path, help="ROS 1 .bag file (or a directory of them) or ROS 2 bag directory")
    p.add_argument("--image-topic", action="append", required=True, metavar="TOPIC",
                   help="sensor_msgs/Image or CompressedImage topic; repeat for several cameras")
    p.add_argument("--map-frame", default="map", help="world frame the poses are expressed in (default map)")
    p.add_argument("--camera-frame", default=None,
                   help="camera frame in tf (default: the images' header.frame_id)")
    p.add_argument("--camera-axes", choices=["optical", "rep103"], default="optical",
                   help="axes of the camera frame: optical (z forward, x right, y down; *_optical_frame) or "
                        "rep103 (x forward, z up; camera_link) (default optical)")
    p.add_argument("--odom-topic", default=None, metavar="TOPIC",
                   help="nav_msgs/Odometry topic giving header.frame_id -> child_frame_id (replaces tf for it)")
    p.add_argument("--camera-in-base", default=None, metavar="x,y,z,qx,qy,qz,qw",
                   help="fixed base->camera transform instead of tf (quaternion scalar last)")
    p.add_argument("--base-frame", default=None,
                   help="frame --camera-in-base is attached to (default: the odometry child frame, else base_link)")
    p.add_argument("--every", type=int, default=1, help="keep every N-th image of each topic (default 1)")
    p.add_argument("--max-gap", type=float, default=1.0,
                   help="skip images inside a gap (s) longer than this between two samples of a moving transform "
                        "(default 1.0; 0 = never)")
    p.add_argument("--group-dt", type=float, default=0.02,
                   help="images of several topics within this many seconds form one trajectory step (default 0.02)")
    p.add_argument("--typestore", default=None,
                   help="message types for bags without embedded definitions, e.g. ros2_humble, ros1_noetic "
                        "(default by bag version)")
    _common(p)
    imp.set_defaults(func=run_import)
    from .nav2map import add_nav2_parser

    add_nav2_parser(fmts)  # not a pose dataset: its own arguments and handler
    return imp


def _embed(cap, args) -> None:
    from ..embed import ensure_embeddings
    from ..encoders import get_encoder

    if args.encoder.startswith("open_clip:"):
        from ..clip import OpenClipEncoder

        enc = OpenClipEncoder.from_id(args.encoder, device=args.device, checkpoint=args.clip_checkpoint)
    else:
        enc = get_encoder(args.encoder, device="cpu" if args.device == "auto" else args.device)
    ensure_embeddings(cap, enc, batch_size=args.batch_size, progress=True, write_to_capture=True)


def run_import(args: argparse.Namespace) -> int:
    """Handler of ``lamp import``: runs the importer, prints a JSON summary, returns 0."""
    from . import import_colmap, import_nerfstudio, import_rosbag, import_tum

    out = Path(args.out)
    common = dict(site=args.site or out.resolve().name, level=args.level, encoder=args.encoder,
                  align=args.align, elevation=args.elevation, overwrite=args.overwrite)
    if args.frame_id:
        common["frame_id"] = args.frame_id
    fmt = args.import_format
    if fmt == "nerfstudio":
        cap = import_nerfstudio(args.src, out, undo_applied_transform=args.undo_applied_transform, **common)
    elif fmt == "colmap":
        cap = import_colmap(args.src, out, image_dir=args.images, **common)
    elif fmt == "tum":
        cap = import_tum(args.src, out, axes=args.axes, images=args.images, rgb_list=args.rgb_list,
                         max_dt=args.max_dt, every=args.every, **common)
    elif fmt == "rosbag":
        cap = import_rosbag(args.src, out, image_topics=args.image_topic, map_frame=args.map_frame,
                            camera_frame=args.camera_frame, camera_axes=args.camera_axes,
                            odom_topic=args.odom_topic, camera_in_base=args.camera_in_base,
                            base_frame=args.base_frame, every=args.every, max_gap=args.max_gap,
                            group_dt=args.group_dt, typestore=args.typestore, **common)
    else:  # pragma: no cover - argparse restricts choices
        raise SystemExit(f"unknown format {fmt!r}")
    if args.embed:
        _embed(cap, args)
    info = cap.meta.get("import", {})
    summary = {"capture": str(out), "site": cap.site, "level": cap.level, "format": info.get("format", fmt),
               "n_poses": len(cap), "skipped": info.get("skipped", {}), "notes": info.get("notes", []),
               "embedded": bool(args.embed)}
    if "alignment" in cap.meta:
        a = cap.meta["alignment"]
        summary["alignment"] = {"scale": a["scale"], "rms_residual_m": a["rms_residual_m"],
                                "max_residual_m": a["max_residual_m"], "n_points": a["n_points"]}
    print(json.dumps(summary, indent=2))
    if summary["skipped"]:
        print(f"note: skipped {sum(summary['skipped'].values())} image(s): {summary['skipped']}", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] not in ("import", "-h", "--help"):
        argv = ["import"] + argv
    parser = argparse.ArgumentParser(prog="python -m lamp_core.importers.cli",
                                     description="Import pose datasets into lamp-capture/1 directories.")
    sub = parser.add_subparsers(dest="command", required=True)
    add_import_subparser(sub)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except LampError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
