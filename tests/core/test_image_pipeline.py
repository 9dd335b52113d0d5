"""End to end on rendered images: TUM import -> open_clip embeddings -> map -> image query.

A corridor of four 6 m segments is driven twice (out along +x at y = 0, back along -x at
y = 1). What a camera sees depends on the segment and the driving direction: eight
distinct scenes of coloured block textures and a white shape, scrolling as the robot
moves. Images are embedded by an open_clip model with random weights (``lamp-tiny``,
test opt-in), so the embeddings only distinguish pixels, not meanings — enough to
check that an image query returns a pose where that image was seen.
"""


import numpy as np
import pytest
from PIL import Image, ImageDraw

pytest.importorskip("open_clip")
build = pytest.importorskip("lamp_core.build")

from lamp_core.bundle import load_bundle  # noqa: E402
from lamp_core.encoders import get_encoder  # noqa: E402
from lamp_core.geometry import base_quat_from_yaw, wrap_angle, yaw_from_camera_quat  # noqa: E402
from lamp_core.importers import import_tum  # noqa: E402

ENCODER = "open_clip:lamp-tiny:random"
SEG, STEP = 6.0, 0.25
PALETTE = [(220, 40, 40), (40, 90, 220), (40, 180, 60), (230, 200, 40), (160, 60, 200), (30, 200, 200),
           (240, 130, 30), (20, 20, 20)]


def render(scene: int, frac: float, size=(96, 72)) -> Image.Image:
    """Scene ``scene`` seen from fraction ``frac`` (0..1) of the way along its segment."""
    rng = np.random.default_rng(scene)
    cells = rng.integers(0, 2, size=(6, 16))
    c0, c1 = np.array(PALETTE[scene % 8]), np.array(PALETTE[(scene * 3 + 5) % 8])
    cells = np.roll(cells, -int(frac * 8), axis=1)[:, :8]
    im = Image.fromarray(np.where(cells[..., None] == 1, c1, c0).astype(np.uint8)).resize(size, Image.NEAREST)
    d = ImageDraw.Draw(im)
    w, h = size
    x0, y0 = int(w * 0.4), int(h * 0.3)
    shape = scene % 4
    if shape == 0:
        d.ellipse([x0, y0, x0 + 24, y0 + 24], fill=(255, 255, 255))
    elif shape == 1:
        d.rectangle([x0, y0, x0 + 20, y0 + 28], fill=(255, 255, 255))
    elif shape == 2:
        d.polygon([(x0, y0 + 26), (x0 + 13, y0), (x0 + 26, y0 + 26)], fill=(255, 255, 255))
    else:
        d.rectangle([x0, 0, x0 + 8, h], fill=(255, 255, 255))
    return im


def view(x: float, direction: int) -> Image.Image:
    seg = min(int(x // SEG), 3)
    frac = (x - seg * SEG) / SEG
    return render(seg * 2 + direction, frac if direction == 0 else 1 - frac)


@pytest.fixture
def corridor(tmp_path, monkeypatch):
    monkeypatch.setenv("LAMP_ALLOW_RANDOM_WEIGHTS", "1")
    rows, t = [], 100.0
    (tmp_path / "rgb").mkdir()
    for direction, y in ((0, 0.0), (1, 1.0)):
        xs = np.arange(0, 4 * SEG, STEP)
        yaw = 0.0 if direction == 0 else np.pi
        for x in (xs if direction == 0 else xs[::-1]):
            view(x, direction).save(tmp_path / "rgb" / f"{t:.6f}.png")
            rows.append((t, x, y, 1.2, *base_quat_from_yaw(yaw)))  # REP 103 body poses
            t += 0.1
    (tmp_path / "odom.txt").write_text("# timestamp tx ty tz qx qy qz qw\n" +
                                       "\n".join(" ".join(repr(float(v)) for v in r) for r in rows))
    return tmp_path


def test_image_query_returns_pose_where_it_was_seen(corridor):
    cap = import_tum(corridor / "odom.txt", corridor / "cap", site="corridor", level="L1", axes="rep103",
                     images=corridor / "rgb", encoder=ENCODER)
    assert len(cap) == 192 and cap.embeddings is None
    cfg = build.BuildConfig.preset("tiny")
    out, report = build.build_map(cap, cfg, corridor / "bundle", progress=False)
    assert report["random_weights"] is True
    assert (corridor / "cap" / ".lamp-cache" / "open_clip__lamp-tiny__random" / "manifest.json").is_file()

    m = load_bundle(out)
    assert m.encoder_id == ENCODER
    enc = get_encoder(ENCODER)
    start = cap.poses[0]
    for seg in range(4):
        for direction, y, heading in ((0, 0.0, 0.0), (1, 1.0, np.pi)):
            x = seg * SEG + 0.5 * SEG
            z = enc.embed_images([view(x, direction)])[0]
            res = m.query(z, start)
            goal = res.goal_pose
            where = f"scene (segment {seg}, direction {direction}) at x = {x}: goal {np.round(goal[:3], 2)}"
            assert np.hypot(goal[0] - x, goal[1] - y) < 4.5, where
            # Facing the way the image was seen (the other pass looks the opposite way, pi away).
            # Only two headings were ever observed, so the field's answer at headings in between
            # is extrapolation: a tolerance of 90 degrees, not a tight one.
            assert abs(wrap_angle(yaw_from_camera_quat(goal[3:]) - heading)) < np.pi / 2, where
            node = m.graph.poses[res.goal_node]
            assert np.hypot(node[0] - x, node[1] - y) < 4.5, where
