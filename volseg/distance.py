"""Euclidean distance transforms on the grid, with a faster backend where it is installed.

The thickness channel (:func:`volseg.thickness.local_thickness`: one transform per ball radius)
and the sealing of leaky shells (:func:`volseg.creases.sealed_solid`: two per ball radius) spend
most of their time in distance transforms.  :func:`distance_to_background` computes
``scipy.ndimage.distance_transform_edt(mask)`` bit for bit, with the ``edt`` package
(Silversmith et al., seung-lab; a dependency of volseg) when it can be imported: it computes the
*squared* distances, integers that float32 holds exactly below 2**24, and their square roots in
float64 are then the very numbers scipy returns (IEEE square roots are correctly rounded, and the
nearest background node's distance does not depend on which of several equally near ones is
found).  It is two to five times faster on one core (``benchmarks/bench_thickness.py``).  scipy
serves where ``edt`` is missing, where a distance could reach 4096 grid spacings (the squares would
leave float32's exact integers) and where the mask has no background node (scipy then measures to
something of its own; ``edt`` returns infinity) — so the result never depends on the backend.
"""

from __future__ import annotations

import numpy as np

#: Squared distances float32 holds exactly (every integer up to 2**24).
_EXACT_SQUARED = 2**24

try:  # the fast backend is optional at import time: volseg works (slower) without it
    import edt as _edt
except ImportError:  # pragma: no cover - edt is a dependency; this is the fallback's reason to exist
    _edt = None


def fast_backend_available() -> bool:
    """Whether :func:`distance_to_background` can use the ``edt`` package."""
    return _edt is not None


def distance_to_background(mask: np.ndarray, backend: str = "auto") -> np.ndarray:
    """Distance from every node of ``mask`` to the nearest node off it, in grid spacings.

    Parameters
    ----------
    mask : (nx, ny, nz) bool
        The nodes whose distance is wanted (True); the others are the background.
    backend : {'auto', 'edt', 'scipy'}
        'auto' (the default) takes ``edt`` where it gives scipy's result exactly (module
        docstring) and scipy elsewhere; 'scipy' forces scipy; 'edt' asks for ``edt`` and
        raises ``RuntimeError`` where it is not installed (tests of the two backends).

    Returns
    -------
    (nx, ny, nz) float64
        ``scipy.ndimage.distance_transform_edt(mask)``: 0 off the mask, at least 1 on it
        (unit spacing, the array's outside not counted as background).
    """
    mask = np.asarray(mask, dtype=bool)
    if backend not in ("auto", "edt", "scipy"):
        raise ValueError(f"unknown backend {backend!r}")
    if backend == "edt" and _edt is None:
        raise RuntimeError("the edt package is not installed")
    squares_exact = sum(int(n) ** 2 for n in mask.shape) < _EXACT_SQUARED
    use_edt = backend == "edt" or (backend == "auto" and _edt is not None and squares_exact)
    if use_edt and mask.size and not mask.all():
        squared = _edt.edtsq(np.ascontiguousarray(mask), black_border=False, parallel=1)
        return np.sqrt(squared, dtype=np.float64)
    from scipy import ndimage

    return ndimage.distance_transform_edt(mask)
