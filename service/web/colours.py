"""Colours shared by the page and ``preview.png``.

Labels use :data:`volseg.output.LABEL_PALETTE` (Okabe–Ito with grey for black, then Paul
Tol's muted scheme: colour-blind safe), exactly the colours the labelled PLY carries.
Eigenfunctions use one diverging map, ColorBrewer's 9-class *RdBu* reversed: blue for
negative, a light grey for zero (the nodal set), red for positive — also readable
with the common colour-vision deficiencies.  Values are scaled symmetrically,
``t = v / max|v|`` in [-1, 1], because the sign of an eigenfunction is arbitrary but
its zero is not.
"""

from __future__ import annotations

import numpy as np

from volseg.output import LABEL_PALETTE, UNLABELLED_COLOUR

#: ColorBrewer RdBu (9 classes), reversed: index 0 is the most negative value.
DIVERGING = np.array(
    [
        [0x21, 0x66, 0xAC],
        [0x43, 0x93, 0xC3],
        [0x92, 0xC5, 0xDE],
        [0xD1, 0xE5, 0xF0],
        [0xF7, 0xF7, 0xF7],
        [0xFD, 0xDB, 0xC7],
        [0xF4, 0xA5, 0x82],
        [0xD6, 0x60, 0x4D],
        [0xB2, 0x18, 0x2B],
    ],
    dtype=np.uint8,
)
DIVERGING.setflags(write=False)

#: Colour of a point whose eigenfunction value is undefined (NaN).
UNDEFINED_COLOUR = np.array([0x88, 0x88, 0x88], dtype=np.uint8)

#: Background of the 3-D view and of the previews (dark, so that the map's light centre shows).
BACKGROUND = "#262a31"


def diverging_colours(values) -> np.ndarray:
    """(N, 3) uint8 colours of ``values`` on :data:`DIVERGING`, symmetric about 0 (NaN grey)."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    finite = np.isfinite(v)
    out = np.empty((v.shape[0], 3), dtype=np.uint8)
    out[:] = UNDEFINED_COLOUR
    if not finite.any():
        return out
    scale = float(np.max(np.abs(v[finite]))) or 1.0
    t = (np.clip(v[finite] / scale, -1.0, 1.0) + 1.0) / 2.0 * (DIVERGING.shape[0] - 1)
    lo = np.floor(t).astype(np.int64).clip(0, DIVERGING.shape[0] - 2)
    w = (t - lo)[:, None]
    rgb = DIVERGING[lo].astype(np.float64) * (1 - w) + DIVERGING[lo + 1].astype(np.float64) * w
    out[finite] = np.rint(rgb).astype(np.uint8)
    return out


def palette_json() -> dict:
    """What the page needs to colour like the PLY and like ``preview.png`` (``/ui/palette.json``)."""
    return {
        "labels": LABEL_PALETTE.tolist(),
        "unlabelled": UNLABELLED_COLOUR.tolist(),
        "diverging": DIVERGING.tolist(),
        "undefined": UNDEFINED_COLOUR.tolist(),
        "background": BACKGROUND,
    }
