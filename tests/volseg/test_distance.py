"""volseg.distance: the edt backend gives scipy's distance transform bit for bit, and the fallbacks."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

import volseg.distance as distance
from volseg.distance import distance_to_background

pytestmark = pytest.mark.skipif(not distance.fast_backend_available(), reason="edt is not installed")


def _masks(seed=0, count=40):
    """Random masks of random sizes and densities, some as strided or Fortran-ordered views."""
    rng = np.random.default_rng(seed)
    for i in range(count):
        shape = tuple(int(n) for n in rng.integers(1, 48, 3))
        mask = rng.random(shape) < rng.uniform(0.3, 0.9995)
        if i % 3 == 1:
            mask = mask[::2, :, ::-1]
        elif i % 3 == 2:
            mask = np.asfortranarray(mask)
        yield mask


def test_edt_is_scipy_bit_for_bit_on_random_masks():
    for mask in _masks():
        assert np.array_equal(distance_to_background(mask, backend="edt"), ndimage.distance_transform_edt(mask))


def test_one_background_node_gives_the_euclidean_distance_to_it():
    mask = np.ones((21, 17, 13), dtype=bool)
    mask[4, 9, 2] = False
    i, j, k = np.indices(mask.shape)
    exact = np.sqrt((i - 4.0) ** 2 + (j - 9.0) ** 2 + (k - 2.0) ** 2)
    for backend in ("edt", "scipy", "auto"):
        assert np.array_equal(distance_to_background(mask, backend=backend), exact), backend


def test_a_mask_without_background_and_an_empty_one_are_scipy_s():
    full = np.ones((5, 6, 7), dtype=bool)
    assert np.array_equal(distance_to_background(full), ndimage.distance_transform_edt(full))
    assert np.array_equal(distance_to_background(~full), np.zeros(full.shape))


def test_distances_past_float32_integers_fall_back_to_scipy():
    """Squares of distances beyond 4096 spacings are not all float32 integers: edt would round them."""
    mask = np.ones((1, 1, 4200), dtype=bool)
    mask[0, 0, 0] = False
    exact = np.arange(4200, dtype=np.float64)[None, None, :]
    assert np.array_equal(distance_to_background(mask), exact)
    assert not np.array_equal(distance_to_background(mask, backend="edt"), exact)


def test_thickness_and_sealing_are_the_same_with_either_backend(monkeypatch):
    """The callers: the local thickness of a holed ball and the sealing of its shell, edt against scipy."""
    from volseg.creases import sealed_solid
    from volseg.thickness import local_thickness

    i, j, k = np.indices((40, 40, 40)) - 19.5
    radius = np.sqrt(i**2 + j**2 + k**2)
    shell = (radius > 13) & (radius < 15)
    shell[(np.abs(i) < 3) & (np.abs(j) < 3) & (k > 0)] = False  # a hole at the top
    ball = radius < 15
    fast = local_thickness(ball), sealed_solid(shell)
    monkeypatch.setattr(distance, "_edt", None)
    slow = local_thickness(ball), sealed_solid(shell)
    assert np.array_equal(fast[0], slow[0]) and fast[0].max() >= 2 * 14 / 1.05
    assert fast[1][1] == slow[1][1] is not None and np.array_equal(fast[1][0], slow[1][0])
    with pytest.raises(RuntimeError):
        distance_to_background(shell, backend="edt")
