"""Things of a band's colour painted into rendered frames, for the tests and the sweep of
``scripts/distractors.py``: FLS pegs standing on the pad and rings lying on it (projected with
the rig's camera and box pose), and long shafts; in the band's exact colour, anti-aliased and
shaded a little. (The variant scene generator renders real ones; these are for development.)"""

from __future__ import annotations

import cv2
import numpy as np

from lapsight.colors import hsv_range_center, hsv_to_bgr

PEG_DIAMETER_MM, PEG_HEIGHT_MM = 6.0, 25.0
RING_OUTER_MM, RING_INNER_MM = 7.0, 4.5  # radii
PAD_CORNERS = ((-70.0, -50.0), (70.0, -50.0), (-70.0, 50.0), (70.0, 50.0))


def band_bgr(rig, name: str) -> np.ndarray:
    """The band's exact colour (BGR float), the one the renderer paints it with."""
    m = rig.instrument(name).marker
    return np.array(hsv_to_bgr(hsv_range_center(m.hsv_low, m.hsv_high)), np.float64)


def _paint(img, bgr, polys, holes=(), axis=None, half_w: float = 1.0) -> None:
    """Paint ``bgr`` into ``img`` over the filled polygons less the holes (raw px, (N, 2) each),
    anti-aliased (coverage from a 4 x supersampled mask), within their bounding box only. With
    ``axis`` (p0, p1), shaded as a cylinder along it: 1 on the axis, 0.8 at ``half_w`` px."""
    allp = np.concatenate([np.asarray(p, float) for p in polys])
    H, W = img.shape[:2]
    x0, y0 = np.maximum(np.floor(allp.min(axis=0)).astype(int) - 2, 0)
    x1, y1 = np.minimum(np.ceil(allp.max(axis=0)).astype(int) + 3, [W, H])
    if x1 <= x0 or y1 <= y0:
        return
    k = 4
    big = np.zeros(((y1 - y0) * k, (x1 - x0) * k), np.uint8)
    for p, val in [(p, 255) for p in polys] + [(p, 0) for p in holes]:
        q = (np.asarray(p, float) - (x0, y0) + 0.5) * k - 0.5
        cv2.fillPoly(big, [np.round(q).astype(np.int32)], val)
    cov = cv2.resize(big, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)[..., None] / 255.0
    shade = np.full((y1 - y0, x1 - x0), 0.92)
    if axis is not None:
        v, u = np.mgrid[y0:y1, x0:x1].astype(np.float64)
        p0, p1 = (np.asarray(p, float) for p in axis)
        d = (p1 - p0) / np.linalg.norm(p1 - p0)
        off = np.abs((u - p0[0]) * -d[1] + (v - p0[1]) * d[0]) / max(half_w, 1e-6)
        shade = 1.0 - 0.2 * np.clip(off, 0.0, 1.0) ** 2
    roi = img[y0:y1, x0:x1]
    col = bgr[None, None, :] * shade[..., None]
    roi[:] = np.clip(roi * (1.0 - cov) + col * cov + 0.5, 0, 255).astype(np.uint8)


def paint_peg(img, cam, pose, base_xy, bgr) -> None:
    """An upright FLS peg on the pad at ``base_xy`` (mm): a cylinder PEG_DIAMETER_MM across and
    PEG_HEIGHT_MM tall, its image axis the projection of the vertical 3D segment, with its top
    face's ellipse."""
    base = np.array([base_xy[0], base_xy[1], 0.0])
    top = base + [0.0, 0.0, PEG_HEIGHT_MM]
    b, t = cam.project_box(np.array([base, top]), pose)
    axis = (t - b) / np.linalg.norm(t - b)
    n = np.array([-axis[1], axis[0]])
    half = []
    for p in (base, top):
        view = p - pose.centre_box
        e = np.array([-view[1], view[0], 0.0]) / np.hypot(view[0], view[1])  # across the view
        ends = cam.project_box(
            np.array([p + 0.5 * PEG_DIAMETER_MM * e, p - 0.5 * PEG_DIAMETER_MM * e]), pose
        )
        half.append(0.5 * np.linalg.norm(ends[0] - ends[1]))
    hb, ht = half
    side = np.array([b + hb * n, t + ht * n, t - ht * n, b - hb * n])
    a = np.linspace(0, 2 * np.pi, 32, endpoint=False)
    cap = t + np.outer(np.cos(a), ht * n) + np.outer(np.sin(a), 0.5 * ht * axis)
    _paint(img, bgr, [side, cap], axis=(b, t), half_w=max(hb, ht))


def paint_ring(img, cam, pose, centre_xy, bgr) -> None:
    """An FLS ring lying on the pad at ``centre_xy`` (mm): the ellipse annulus between the images
    of two circles on the pad, radii RING_OUTER_MM and RING_INNER_MM."""
    a = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    circle = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
    c = np.array([centre_xy[0], centre_xy[1], 0.0])
    outer = cam.project_box(c + RING_OUTER_MM * circle, pose)
    inner = cam.project_box(c + RING_INNER_MM * circle, pose)
    _paint(img, bgr, [outer], [inner])


def paint_shaft(img, p0, p1, width_px: float, bgr) -> None:
    """A long shaft of the band's colour from image point ``p0`` to ``p1``, ``width_px`` wide."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    d = (p1 - p0) / np.linalg.norm(p1 - p0)
    n = np.array([-d[1], d[0]]) * width_px / 2
    _paint(
        img, bgr, [np.array([p0 + n, p1 + n, p1 - n, p0 - n])], axis=(p0, p1), half_w=width_px / 2
    )


def paint_pegs_and_rings(img, rig, cam, pose) -> None:
    """At each pad corner, for each band colour, an upright peg and a ring beside it (as on the
    independently rendered box of issue 12)."""
    for x, y in PAD_CORNERS:
        for j, ins in enumerate(rig.instruments):
            bgr = band_bgr(rig, ins.name)
            peg = (x - np.sign(x) * 14.0 * j, y)
            paint_peg(img, cam, pose, peg, bgr)
            paint_ring(img, cam, pose, (peg[0] - np.sign(x) * 4.0, peg[1] - np.sign(y) * 18.0), bgr)


def shaft_beside(corners: np.ndarray, toward: np.ndarray, width_px: float, size):
    """The ends (2,), (2,) of a shaft ``width_px`` wide across the whole image that passes
    7 px clear of the band (corners (4, 2)), beyond the reach of its edge scans, at 60 degrees
    from the direction toward its trocar: inside the band's search window, never toward its
    trocar."""
    c = corners.mean(axis=0)
    d = np.array([[0.5, -0.866], [0.866, 0.5]]) @ toward
    n = np.array([-d[1], d[0]])
    clear = np.abs((corners - c) @ n).max() + 0.5 * width_px + 7.0
    p = c + clear * n
    span = 2.0 * max(size)
    return p - span * d, p + span * d
