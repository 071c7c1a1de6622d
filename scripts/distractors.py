#!/usr/bin/env python
"""Things of the band's colour that are not the band (issue 12, item 6): a sweep of random
layouts of FLS pegs, rings and long shafts in the bands' exact colours, painted into rendered
frames (``tests/distractors.py``), tracked by a fresh tracker from its start-up searches on.

Per layout, six distractors, each a peg, a ring or a shaft of either band's colour at a random
place on the pad (shafts in a random direction), and two runs of four frames:

* **absent**: one instrument (the left, then the right) is not in the box; every ``detected``
  of it is a false detection;
* **present**: box-edges frames at a random time, the distractors at least 7 px clear of both
  bands (closer, the colour masks can merge), tracked with and without them: how many visible
  band-frames are detected each way, and how far the corners move (they should not).

Prints a table per set-up (resolution and JPEG quality) and writes JSON::

    .venv/bin/python scripts/distractors.py                       # the default set-ups
    .venv/bin/python scripts/distractors.py --setup 1280x720:85 --layouts 10
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # tests/distractors.py paints them

from tests.distractors import band_bgr, paint_peg, paint_ring, paint_shaft  # noqa: E402

from lapsight.synthetic import scenarios  # noqa: E402
from lapsight.synthetic.render import Renderer  # noqa: E402
from lapsight.synthetic.scene import default_rig  # noqa: E402
from lapsight.tracking.tracker import DETECTED, MarkerTracker  # noqa: E402

FRAMES = 4
DISTRACTORS = 6
CLEAR_PX = 7
MOVED_PX = 0.05
DEFAULT_SETUPS = ("320x240:90", "640x480:100", "640x480:85", "640x480:70", "1280x720:85")


def _jpeg(img: np.ndarray, quality: int) -> np.ndarray:
    if quality >= 100:
        return img
    _, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)


def _layout(rig, ren, rng, keep_clear: np.ndarray | None):
    """Six painters (each paints one distractor into an image), drawn at random; with
    ``keep_clear`` (N, 2) px, none within CLEAR_PX of those points."""
    W, H = ren.cam.width, ren.cam.height
    out = []
    while len(out) < DISTRACTORS:
        name = rig.instruments[int(rng.integers(2))].name
        bgr = band_bgr(rig, name) * rng.uniform(0.85, 1.0)
        x, y = rng.uniform(-75, 75), rng.uniform(-55, 55)
        kind = int(rng.integers(3))
        if kind == 0:

            def paint(im, xy=(x, y), c=bgr):
                paint_peg(im, ren.cam, ren.pose, xy, c)
        elif kind == 1:

            def paint(im, xy=(x, y), c=bgr):
                paint_ring(im, ren.cam, ren.pose, xy, c)
        else:
            p0 = ren.cam.project_box(np.array([[x, y, rng.uniform(0, 60)]]), ren.pose)[0]
            a = rng.uniform(0, np.pi)
            p1 = p0 + 0.6 * W * np.array([np.cos(a), np.sin(a)])
            width = 5.0 / 220.0 * ren.cam.fx  # a 5 mm shaft 220 mm away

            def paint(im, ends=(p0, p1), w=width, c=bgr):
                paint_shaft(im, ends[0], ends[1], w, c)

        if keep_clear is not None:
            probe = np.zeros((H, W, 3), np.uint8)
            paint(probe)
            k = 2 * CLEAR_PX + 1
            near = cv2.dilate((probe.max(axis=2) > 0).astype(np.uint8), np.ones((k, k), np.uint8))
            p = np.round(keep_clear).astype(int)
            inside = (p[:, 0] >= 0) & (p[:, 0] < W) & (p[:, 1] >= 0) & (p[:, 1] < H)
            if near[p[inside, 1], p[inside, 0]].any():
                continue
        out.append(paint)
    return out


def sweep(width: int, height: int, quality: int, layouts: int, seed: int) -> dict:
    rig = default_rig(width, height)
    ren = Renderer(rig, seed=0)
    scen = scenarios.build("box-edges", rig, seed=0)
    rng = np.random.default_rng(seed)
    names = [ins.name for ins in rig.instruments]
    false_det = {n: 0 for n in names}
    absent_frames = 0
    present = {"band_frames": 0, "detected_without": 0, "detected_with": 0}
    moved: list[float] = []
    for r in range(layouts):
        # Absent: one instrument out of the box, its colour's distractors everywhere.
        gone = names[r % 2]
        t0 = float(rng.uniform(1.0, scen.duration_s - 1.0))
        poses = [p for p in scen.poses_at(t0) if p.name != gone]
        img, _ = ren.render(poses, None, rng)
        for paint in _layout(rig, ren, rng, None):
            paint(img)
        img = _jpeg(img, quality)
        tracker = MarkerTracker(rig)
        for f in range(FRAMES):
            obs = {o.instrument: o for o in tracker(img, t0 + f / 25.0)}
            false_det[gone] += obs[gone].status == DETECTED
            absent_frames += 1
        # Present: the bands in view, the distractors clear of them.
        t0 = float(rng.uniform(1.0, scen.duration_s - 1.0))
        frames = []
        for f in range(FRAMES):
            im, truths = ren.render(scen.poses_at(t0 + f / 25.0), None, rng)
            frames.append((t0 + f / 25.0, im, {tr.name: tr for tr in truths}))
        bands = np.concatenate(
            [tr.corners_px for _, _, ts in frames for tr in ts.values()] + [np.zeros((0, 2))]
        )
        bands = bands[np.isfinite(bands).all(axis=1)]
        painters = _layout(rig, ren, rng, bands)
        runs = []
        for painted in (False, True):
            tracker = MarkerTracker(rig)
            run = []
            for t, im, _ in frames:
                im = im.copy()
                if painted:
                    for paint in painters:
                        paint(im)
                run.append({o.instrument: o for o in tracker(_jpeg(im, quality), t)})
            runs.append(run)
        for f, (_t, _im, truths) in enumerate(frames):
            for name, tr in truths.items():
                if tr.visibility != "visible":
                    continue
                a, b = runs[0][f][name], runs[1][f][name]
                present["band_frames"] += 1
                present["detected_without"] += a.status == DETECTED
                present["detected_with"] += b.status == DETECTED
                if a.status == DETECTED and b.status == DETECTED:
                    moved.append(float(np.abs(a.corners_px - b.corners_px).max()))
    m = np.array(moved) if moved else np.zeros(1)
    return {
        "resolution": f"{width}x{height}",
        "jpeg_quality": quality,
        "layouts": layouts,
        "absent": {"frames": absent_frames, "false_detections": false_det},
        "present": {
            **present,
            "corners_moved_px": {
                "median": float(np.median(m)),
                "p95": float(np.percentile(m, 95)),
                "max": float(m.max()),
                f"over_{MOVED_PX}_px": int((m > MOVED_PX).sum()),
                "n": len(moved),
            },
        },
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--setup", action="append", help="WIDTHxHEIGHT:JPEG (100: none); repeatable")
    ap.add_argument("--layouts", type=int, default=30, help="random layouts per set-up")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=ROOT / "benchmarks/results/distractors.json")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    results = []
    header = (
        f"{'set-up':<14} {'absent fr':>9} {'false det':>9} {'band-fr':>8} "
        f"{'det w/o':>8} {'det with':>8} {'moved>0.05':>10} {'max px':>7}"
    )
    print(header)
    for i, setup in enumerate(args.setup or DEFAULT_SETUPS):
        size, _, q = setup.partition(":")
        w, h = (int(v) for v in size.split("x"))
        t = time.perf_counter()
        r = sweep(w, h, int(q or 100), args.layouts, args.seed + i)
        r["seconds"] = time.perf_counter() - t
        results.append(r)
        a, p = r["absent"], r["present"]
        mv = p["corners_moved_px"]
        print(
            f"{setup:<14} {a['frames']:>9} {sum(a['false_detections'].values()):>9} "
            f"{p['band_frames']:>8} {p['detected_without']:>8} {p['detected_with']:>8} "
            f"{mv[f'over_{MOVED_PX}_px']:>10} {mv['max']:>7.2f}",
            flush=True,
        )
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"benchmark": "distractors", "setups": results}, indent=1))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
