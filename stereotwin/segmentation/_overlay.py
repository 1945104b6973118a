"""The review image: outlines of the accepted and rejected particles over the image."""

from __future__ import annotations

import io

import numpy as np

from ..errors import ParameterError
from ._records import Segmentation
from ._threshold import _check_image


_GREEN = (40, 220, 60)
_ORANGE = (255, 150, 0)
_RED = (235, 40, 40)


def overlay_png(image, segmentation: Segmentation, *, max_side: int = 2048) -> bytes:
    """Review PNG: the image in grey, accepted outlines green, rejected red (border: orange).

    Parameters
    ----------
    image : array_like, shape (H, W)
        The segmented image (shown between its 0.5 and 99.5 percentiles).
    segmentation : Segmentation
        Its segmentation (labels of the same shape).
    max_side : int
        The PNG is block-reduced by an integer factor so that its longer side is at most this.

    Returns
    -------
    bytes
        PNG file contents (RGB). Particle ids are written beside each centroid when the
        particle is at least 12 display pixels wide.
    """
    from PIL import Image, ImageDraw

    img = _check_image(image)
    labels = segmentation.labels
    if labels.shape != img.shape:
        raise ParameterError(f"image shape {img.shape} differs from the labels' {labels.shape}")
    if isinstance(max_side, bool) or not isinstance(max_side, (int, np.integer)) or max_side < 16:
        raise ParameterError(f"max_side must be an int >= 16, got {max_side!r}")
    h, w = img.shape
    f = max(1, -(-max(h, w) // int(max_side)))
    lo, hi = np.percentile(img[::f, ::f], [0.5, 99.5])
    hi = hi if hi > lo else lo + 1.0
    grey = np.clip((img - lo) / (hi - lo) * 255.0, 0, 255)
    hb, wb = h // f, w // f
    grey = grey[: hb * f, : wb * f].reshape(hb, f, wb, f).mean(axis=(1, 3))
    rgb = np.repeat(grey.astype(np.uint8)[:, :, None], 3, axis=2)
    # outlines: labelled pixels with a differently labelled 4-neighbour
    lab = labels
    edge = np.zeros(lab.shape, dtype=bool)
    edge[1:, :] |= lab[1:, :] != lab[:-1, :]
    edge[:-1, :] |= lab[:-1, :] != lab[1:, :]
    edge[:, 1:] |= lab[:, 1:] != lab[:, :-1]
    edge[:, :-1] |= lab[:, :-1] != lab[:, 1:]
    edge &= lab > 0
    n = int(lab.max())
    colour = np.zeros((n + 1, 3), dtype=np.uint8)
    for p in segmentation.particles:
        colour[p.id] = _GREEN if p.accepted else (_ORANGE if p.reason == "border" else _RED)
    edge_lab = np.where(edge, lab, 0)[: hb * f, : wb * f]
    if f > 1:
        edge_lab = edge_lab.reshape(hb, f, wb, f).max(axis=(1, 3))
    on = edge_lab > 0
    rgb[on] = colour[edge_lab[on]]
    pil = Image.fromarray(rgb, mode="RGB")
    draw = ImageDraw.Draw(pil)
    for p in segmentation.particles:
        r0, c0, r1, c1 = p.bbox
        if max(r1 - r0, c1 - c0) / f < 12:
            continue
        y, x = p.centroid_px[0] / f, p.centroid_px[1] / f
        col = _GREEN if p.accepted else (_ORANGE if p.reason == "border" else _RED)
        draw.text((x - 4, y - 5), str(p.id), fill=col)
    buf = io.BytesIO()
    pil.save(buf, format="PNG", optimize=False)
    return buf.getvalue()

