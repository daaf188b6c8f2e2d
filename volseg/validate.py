"""Checks that a cloud can be segmented, and removal of duplicate points.

The density of the paper (eq. 6) is a sum over points, so a duplicated point counts
twice, and a flat or linear cloud has no volume for the Laplace–Beltrami operator to
live on; both are caught here, before any grid is built.
"""

from __future__ import annotations

import logging

import numpy as np

from .errors import DegenerateInput, InputError

log = logging.getLogger(__name__)

#: Largest coordinate magnitude accepted: squared distances of larger values
#: overflow float64 (1e150² = 1e300, close to the 1.8e308 limit).
MAX_ABS_COORDINATE = 1e150
#: Singular values of the centred cloud below this fraction of the largest one
#: mean the cloud spans fewer than three dimensions.
FLATNESS_TOLERANCE = 1e-9


def validate_points(points, min_points: int = 10) -> np.ndarray:
    """Check a cloud and return it as a C-contiguous ``(N, 3)`` float64 array.

    Parameters
    ----------
    points : (N, 3) array_like
    min_points : int
        Fewest *distinct* points accepted.

    Returns
    -------
    (N, 3) float64 ndarray
        The input (duplicates included), in input order.

    Raises
    ------
    InputError
        Not an (N, 3) numeric array, a NaN or infinite coordinate (``where`` names the
        first bad point), or a coordinate with ``|x| > 1e150``.
    DegenerateInput
        Fewer than ``min_points`` distinct points, or all points collinear or
        coplanar (relative singular value of the centred points below 1e-9).
    """
    validated, _, _ = _validate(points, min_points)
    return validated


def distinct_points(points, min_points: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Validate the cloud and remove exact duplicates.

    Decision: duplicates are removed (with a WARNING giving their count) rather than
    refused, because scanners and mesh exports produce them routinely. Outputs stay
    aligned to the input: every duplicate gets the result of its kept copy through
    ``inverse``.

    Parameters
    ----------
    points : (N, 3) array_like
    min_points : int
        Passed to :func:`validate_points`.

    Returns
    -------
    unique : (M, 3) float64
        Distinct points in order of first occurrence.
    inverse : (N,) int64
        ``unique[inverse]`` equals the input exactly (by value).
    """
    validated, unique, inverse = _validate(points, min_points)
    removed = validated.shape[0] - unique.shape[0]
    if removed:
        log.warning("removed %d duplicate point(s): %d of %d points are distinct; duplicates get the "
                    "result of their first copy", removed, unique.shape[0], validated.shape[0])
    return unique, inverse


def _validate(points, min_points: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All checks; returns the validated array, its distinct rows and the inverse map."""
    array = _as_float_array(points)
    _check_finite_and_bounded(array)
    unique, inverse = _unique_rows_stable(array)
    if unique.shape[0] < min_points:
        raise DegenerateInput(
            f"only {unique.shape[0]} distinct point(s) ({array.shape[0]} given); at least {min_points} are needed",
            where="points")
    _check_not_flat(unique)
    return array, unique, inverse


def _as_float_array(points) -> np.ndarray:
    try:
        array = np.ascontiguousarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"points must be numbers: {exc}", where="points") from exc
    if array.ndim != 2 or array.shape[1] != 3:
        raise InputError(f"points must have shape (N, 3), not {array.shape}", where="points")
    return array


def _check_finite_and_bounded(array: np.ndarray) -> None:
    bad = ~np.isfinite(array).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(f"point {i} has a non-finite coordinate {tuple(float(v) for v in array[i])} "
                         f"({int(bad.sum())} point(s) affected)", where=f"point {i}")
    huge = (np.abs(array) > MAX_ABS_COORDINATE).any(axis=1)
    if huge.any():
        i = int(np.argmax(huge))
        raise InputError(f"point {i} has a coordinate larger than {MAX_ABS_COORDINATE:g} in magnitude "
                         f"({float(np.abs(array[i]).max()):g}); squared distances would overflow — rescale the cloud",
                         where=f"point {i}")


def _unique_rows_stable(array: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct rows in order of first occurrence, and the inverse map.

    A stable lexicographic sort puts equal rows next to each other with the earliest
    first, so each group's first sorted entry is its first occurrence.
    """
    n = array.shape[0]
    if n == 0:
        return array.copy(), np.zeros(0, dtype=np.int64)
    order = np.lexsort((array[:, 2], array[:, 1], array[:, 0]))
    ordered = array[order]
    starts_group = np.empty(n, dtype=bool)
    starts_group[0] = True
    starts_group[1:] = (ordered[1:] != ordered[:-1]).any(axis=1)
    group_of_sorted = np.cumsum(starts_group) - 1
    first_index = order[starts_group]
    # Renumber groups by first occurrence so that unique keeps input order.
    by_first = np.argsort(first_index, kind="stable")
    new_number = np.empty_like(by_first)
    new_number[by_first] = np.arange(by_first.shape[0])
    inverse = np.empty(n, dtype=np.int64)
    inverse[order] = new_number[group_of_sorted]
    return array[first_index[by_first]], inverse


def _check_not_flat(unique: np.ndarray) -> None:
    """DegenerateInput when the distinct points span fewer than three dimensions."""
    centred = unique - unique.mean(axis=0)
    # Fewer than three points give fewer singular values; the missing ones are zero.
    singular = np.zeros(3)
    computed = np.linalg.svd(centred, compute_uv=False)
    singular[: computed.shape[0]] = computed
    if singular[0] == 0.0:
        raise DegenerateInput("all points coincide", where="points")
    relative = singular / singular[0]
    if relative[1] < FLATNESS_TOLERANCE:
        raise DegenerateInput("all points are collinear (the cloud spans a line, not a volume)", where="points")
    if relative[2] < FLATNESS_TOLERANCE:
        raise DegenerateInput("all points are coplanar (the cloud spans a plane, not a volume)", where="points")
