"""Pictures without a browser: ``GET /v1/jobs/{id}/preview.png``.

:func:`render_preview` draws a cloud coloured by label (the PLY's palette) or by an
eigenfunction (the page's diverging map) from a few fixed views, headlessly with
matplotlib's Agg renderer (no display, no pyplot state).  Each view is an orthographic
projection drawn back to front (painter's algorithm) with a mild depth shading, so
the near side of the shape covers the far side as in the page's 3-D view.

Views (y is up, as in the page): ``iso`` (from the front right, above: the page's
initial view), ``front`` (looking along −z), ``side`` (along −x), ``top`` (down −y),
and ``all`` — the four in a 2×2 grid.  A legend band names the regions with their
sizes, or shows the colour bar of the mode with its eigenvalue.
"""

from __future__ import annotations

import io
import math
import threading
from collections import OrderedDict
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, Query
from fastapi.responses import Response

from .api import JobId, Svc, _binary, _download_stem, _job_or_404, _load, _mode_or_404, _problems, _require
from .web.colours import BACKGROUND, DIVERGING, diverging_colours

router = APIRouter()

View = Literal["all", "iso", "front", "side", "top"]
VIEWS: tuple[str, ...] = ("iso", "front", "side", "top")

#: Yaw and pitch (degrees) of the ``iso`` view; the page's viewer starts there too.
ISO_YAW, ISO_PITCH = 35.0, 25.0

#: At most this many points are drawn (a fixed random subset of bigger clouds).
MAX_DRAWN = 200_000

_TEXT = "#e8e8e8"
_MUTED = "#a8adb5"


def _iso_axes(yaw: float = ISO_YAW, pitch: float = ISO_PITCH) -> tuple[np.ndarray, np.ndarray]:
    t, p = math.radians(yaw), math.radians(pitch)
    d = np.array([math.cos(p) * math.sin(t), math.sin(p), math.cos(p) * math.cos(t)])  # towards the eye
    right = np.cross([0.0, 1.0, 0.0], d)
    right /= np.linalg.norm(right)
    return right, np.cross(d, right)


def view_axes(view: str) -> tuple[np.ndarray, np.ndarray]:
    """(right, up) unit vectors of a fixed view; the eye looks along −(right × up)."""
    if view == "iso":
        return _iso_axes()
    table = {
        "front": ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
        "side": ((0.0, 0.0, -1.0), (0.0, 1.0, 0.0)),
        "top": ((1.0, 0.0, 0.0), (0.0, 0.0, -1.0)),
    }
    right, up = table[view]
    return np.array(right), np.array(up)


def _panel(fig, rect, pts, colours, view: str, px: tuple[float, float], dpi: float, spacing: float, fontsize):
    """Draw one view into the figure rectangle ``rect`` (figure fractions) of ``px`` pixels.

    ``spacing`` is the typical distance between neighbouring points: each point is a
    disc a little larger than that, so a sampled surface looks closed.
    """
    ax = fig.add_axes(rect)
    ax.set_facecolor(BACKGROUND)
    ax.set_axis_off()
    right, up = view_axes(view)
    x, y, depth = pts @ right, pts @ up, pts @ np.cross(right, up)
    order = np.argsort(depth, kind="stable")  # far first
    pw, ph = max(px[0], 1.0), max(px[1], 1.0)
    ex = max(float(np.ptp(x)), 1e-12)
    ey = max(float(np.ptp(y)), 1e-12)
    scale = 0.9 * min(pw / ex, ph / ey)  # pixels per unit, the same on both axes
    cx, cy = (x.max() + x.min()) / 2, (y.max() + y.min()) / 2
    ax.set_xlim(cx - pw / (2 * scale), cx + pw / (2 * scale))
    ax.set_ylim(cy - ph / (2 * scale), cy + ph / (2 * scale))
    diameter = float(np.clip(1.8 * spacing * scale, 1.2, 12.0))  # neighbours' discs touch: a closed surface
    dn = depth - depth.min()
    shade = 0.72 + 0.28 * (dn / max(float(dn.max()), 1e-12))
    rgb = colours.astype(np.float64) / 255.0 * shade[:, None]
    ax.scatter(
        x[order],
        y[order],
        s=(diameter * 72.0 / dpi) ** 2,
        c=rgb[order],
        marker="o",
        linewidths=0,
    )
    if fontsize:
        ax.text(0.02, 0.97, view, transform=ax.transAxes, color=_MUTED, fontsize=fontsize, va="top", ha="left")
    return ax


def render_preview(
    points,
    *,
    labels=None,
    values=None,
    width: int = 800,
    height: int = 600,
    view: str = "all",
    title: str | None = None,
    mode: int | None = None,
    eigenvalue: float | None = None,
) -> bytes:
    """A PNG of exactly ``width`` × ``height`` pixels of the cloud, by ``labels`` or by ``values``.

    Parameters
    ----------
    points : (N, 3) array_like
    labels : (N,) int array_like, optional
        Colours from :data:`volseg.output.LABEL_PALETTE` (as in the labelled PLY).
    values : (N,) float array_like, optional
        An eigenfunction at the points; diverging map symmetric about 0, NaN grey.
    view : 'all', 'iso', 'front', 'side' or 'top'
    title, mode, eigenvalue : shown in the picture when it is large enough for text.
    """
    from matplotlib.figure import Figure
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from PIL import Image

    from volseg.output import label_colors

    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if (labels is None) == (values is None):
        raise ValueError("give exactly one of labels and values")
    if labels is not None:
        lab = np.asarray(labels).astype(np.int64).reshape(-1)
        colours = label_colors(lab)
    else:
        val = np.asarray(values, dtype=np.float64).reshape(-1)
        colours = diverging_colours(val)
    if colours.shape[0] != pts.shape[0]:
        raise ValueError(f"{colours.shape[0]} labels or values for {pts.shape[0]} points")
    width, height = int(width), int(height)
    if view not in ("all", *VIEWS):
        raise ValueError(f"unknown view {view!r}")

    drawn = np.arange(pts.shape[0])
    if pts.shape[0] > MAX_DRAWN:
        drawn = np.sort(np.random.default_rng(0).choice(pts.shape[0], MAX_DRAWN, replace=False))
    dpts = pts[drawn] - (pts.min(axis=0) + pts.max(axis=0)) / 2 if len(pts) else pts
    dcol = colours[drawn]

    spacing = _point_spacing(dpts)
    dpi = 100.0
    fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi, facecolor=BACKGROUND)
    FigureCanvasAgg(fig)
    text = width >= 320 and height >= 240
    font = float(np.clip(min(width, height) / 48.0, 7.0, 14.0))
    top_band = (font * 2.0 / 72.0 * dpi) / height if text and title else 0.0
    legend_band = (font * 3.2 / 72.0 * dpi) / height if text else 0.0
    body_h = 1.0 - top_band - legend_band

    views = list(VIEWS) if view == "all" else [view]
    cols = 2 if len(views) > 1 else 1
    rows = math.ceil(len(views) / cols)
    gap = 0.006
    for i, v in enumerate(views):
        r, c = divmod(i, cols)
        w = 1.0 / cols
        h = body_h / rows
        rect = [c * w + gap, legend_band + (rows - 1 - r) * h + gap, w - 2 * gap, h - 2 * gap]
        px = (rect[2] * width, rect[3] * height)
        _panel(fig, rect, dpts, dcol, v, px, dpi, spacing, font * 0.9 if text else None)

    if text and title:
        fig.text(0.012, 1.0 - top_band / 2, title, color=_TEXT, fontsize=font * 1.1, va="center", ha="left")
    if text and labels is not None:
        _label_legend(fig, lab, legend_band, font, width)
    elif text:
        _value_legend(fig, legend_band, font, mode, eigenvalue, values)

    fig.canvas.draw()
    rgba = np.asarray(fig.canvas.buffer_rgba())
    out = np.zeros((height, width, 4), dtype=np.uint8)
    out[..., :3] = np.array([int(BACKGROUND[i : i + 2], 16) for i in (1, 3, 5)], dtype=np.uint8)
    out[..., 3] = 255
    hh, ww = min(height, rgba.shape[0]), min(width, rgba.shape[1])
    out[:hh, :ww] = rgba[:hh, :ww]
    buf = io.BytesIO()
    Image.fromarray(out[..., :3], "RGB").save(buf, format="PNG", optimize=False, compress_level=6)
    return buf.getvalue()


def _point_spacing(pts: np.ndarray) -> float:
    """Median distance from a point to its nearest neighbour (on at most 20 000 of them)."""
    from scipy.spatial import cKDTree

    if len(pts) < 2:
        return 1.0
    sample = pts if len(pts) <= 20_000 else pts[np.random.default_rng(1).choice(len(pts), 20_000, replace=False)]
    d, _ = cKDTree(pts).query(sample, k=2)
    nn = d[:, 1][d[:, 1] > 0]
    if nn.size == 0:
        return 1.0
    return float(np.median(nn))


def _label_legend(fig, labels: np.ndarray, band: float, font: float, width: int) -> None:
    """Swatches with region sizes along the bottom band: shorter texts, then fewer, when they do not fit."""
    from matplotlib.patches import Rectangle

    from volseg.output import label_colors

    ids, counts = np.unique(labels, return_counts=True)
    total = max(int(counts.sum()), 1)
    renderer = fig.canvas.get_renderer()
    sw = font * 1.1 / 72.0 * 100.0 / width  # swatch width, figure fraction
    gap = font * 1.6 / 72.0 * 100.0 / width
    y = band / 2

    def text_width(text: str) -> float:
        t = fig.text(0, 0, text, fontsize=font)
        w = t.get_window_extent(renderer).width / width
        t.remove()
        return w

    def long(lab: int, cnt: int) -> str:
        return f"{'region %d' % lab if lab >= 0 else 'unlabelled'}: {cnt} ({100.0 * cnt / total:.0f} %)"

    def medium(lab: int, cnt: int) -> str:
        return f"{lab if lab >= 0 else '–'}: {cnt} ({100.0 * cnt / total:.0f} %)"

    def short(lab: int, cnt: int) -> str:
        return f"{lab if lab >= 0 else '–'}: {100.0 * cnt / total:.0f} %"

    items = list(zip(ids.tolist(), counts.tolist(), strict=True))
    for form in (long, medium, short):
        texts = [form(lab, cnt) for lab, cnt in items]
        widths = [sw * 1.5 + text_width(t) + gap for t in texts]
        if 0.015 + sum(widths) <= 0.99:
            break
    more = text_width(f"… {len(items)} more") + gap
    x, shown = 0.015, 0
    for i, w in enumerate(widths):
        room = 0.99 - (more if i < len(items) - 1 else 0.0)
        if x + w - gap > room:
            break
        lab = items[i][0]
        rgb = label_colors(np.array([lab]))[0] / 255.0
        fig.patches.append(
            Rectangle((x, y - band * 0.18), sw, band * 0.36, transform=fig.transFigure, facecolor=rgb, edgecolor="none")
        )
        fig.text(x + sw * 1.5, y, texts[i], color=_TEXT, fontsize=font, va="center", ha="left")
        x += w
        shown += 1
    if shown < len(items):
        fig.text(x, y, f"… {len(items) - shown} more", color=_MUTED, fontsize=font, va="center", ha="left")


def _value_legend(fig, band: float, font: float, mode, eigenvalue, values) -> None:
    ax = fig.add_axes([0.35, band * 0.55, 0.5, band * 0.3])
    grad = np.linspace(0, 1, 256)[None, :]
    from matplotlib.colors import LinearSegmentedColormap

    cmap = LinearSegmentedColormap.from_list("volseg_diverging", DIVERGING / 255.0)
    ax.imshow(grad, aspect="auto", cmap=cmap, extent=(-1, 1, 0, 1))
    ax.set_yticks([])
    ax.set_xticks([-1, 0, 1])
    v = np.asarray(values, dtype=np.float64)
    m = float(np.nanmax(np.abs(v))) if np.isfinite(v).any() else 1.0
    ax.set_xticklabels([f"−{m:.3g}", "0", f"+{m:.3g}"], color=_TEXT, fontsize=font * 0.85)
    ax.tick_params(colors=_MUTED, length=2, pad=1)
    for s in ax.spines.values():
        s.set_visible(False)
    name = f"mode {mode}" if mode is not None else "eigenfunction"
    lam = f", λ = {eigenvalue:.4g}" if eigenvalue is not None and math.isfinite(eigenvalue) else ""
    fig.text(0.015, band / 2, f"{name}{lam}", color=_TEXT, fontsize=font, va="center", ha="left")


# --------------------------------------------------------------------------- the route

_CACHE: OrderedDict[tuple, bytes] = OrderedDict()
_CACHE_SIZE = 32
_LOCK = threading.Lock()  # one rendering at a time: matplotlib's font and text caches are shared


def _cached_render(key: tuple, make) -> bytes:
    with _LOCK:
        hit = _CACHE.get(key)
        if hit is not None:
            _CACHE.move_to_end(key)
            return hit
        data = make()
        _CACHE[key] = data
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
        return data


@router.get(
    "/v1/jobs/{job_id}/preview.png",
    operation_id="get_preview_png",
    tags=["results"],
    summary="A picture of the labelled cloud (or of an eigenfunction) from fixed views",
    description="Rendered on the server with matplotlib (Agg), no browser needed: the cloud coloured by label "
    "(the palette of the labelled PLY) with the region sizes, or with `?mode=k` by that eigenfunction "
    "(diverging map, blue < 0 < red, symmetric about 0), seen from `view`: `iso` (front right, above — "
    "the page's initial view), `front` (along −z), `side` (along −x), `top` (down −y), or `all` four "
    "(default). Exactly `width` × `height` pixels; text is left out below 320 × 240. Labels need the "
    "job to have succeeded, a mode only its eigensolve stage.",
    response_class=Response,
    responses={
        200: _binary("image/png", "A PNG of `width` × `height` pixels."),
        **_problems(404, 409, 422, 503),
    },
)
def get_preview_png(
    job_id: JobId,
    svc: Svc,
    width: Annotated[int, Query(ge=64, le=2048, description="Width in pixels.")] = 800,
    height: Annotated[int, Query(ge=64, le=2048, description="Height in pixels.")] = 600,
    mode: Annotated[
        int | None,
        Query(ge=0, le=63, description="Colour by this eigenfunction instead of the labels (0 = constant mode)."),
    ] = None,
    view: Annotated[View, Query(description="Which fixed view(s).")] = "all",
) -> Response:
    rec = _job_or_404(svc, job_id)
    stem = _download_stem(svc, rec)
    if mode is None:
        _require(rec, "labels")
        key = ("labels", rec.keys["segmentation"], rec.cloud_id, width, height, view, stem)

        def make() -> bytes:
            labels = _load(svc, "segmentation", rec.keys["segmentation"], ["labels"]).arrays["labels"]
            points = _load(svc, "clouds", rec.cloud_id, ["points"]).arrays["points"]
            regions = int(np.unique(labels[labels >= 0]).size)
            return render_preview(
                points, labels=labels, width=width, height=height, view=view, title=f"{stem}: {regions} regions"
            )

        name = f"{stem}-preview.png"
    else:
        _require(rec, "eigenfunctions", "eigensolve")
        art = _load(svc, "eigen", rec.keys["eigen"], ["eigenvalues"])
        _mode_or_404(art, mode)
        key = ("mode", rec.keys["eigen"], rec.cloud_id, mode, width, height, view, stem)

        def make() -> bytes:
            eig = _load(svc, "eigen", rec.keys["eigen"], ["eigenvalues", "point_values"])
            points = _load(svc, "clouds", rec.cloud_id, ["points"]).arrays["points"]
            lam = float(eig.arrays["eigenvalues"][mode])
            return render_preview(
                points,
                values=eig.arrays["point_values"][:, mode],
                width=width,
                height=height,
                view=view,
                title=f"{stem}: eigenfunction {mode}",
                mode=mode,
                eigenvalue=lam,
            )

        name = f"{stem}-mode-{mode}-preview.png"
    data = _cached_render(key, make)
    return Response(data, media_type="image/png", headers={"Content-Disposition": f'inline; filename="{name}"'})
