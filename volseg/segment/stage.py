"""The pipeline's segmentation stage: modes → features → algorithm → labels.

segment_eigenfunctions
    One segmentation of a cloud from its density and eigen stages: the modes (``auto_modes``),
    the features (eigenfunctions weighted by √(λ1/λj), and the thickness channel), the
    paper's Algorithms 1/2 or the recursive splits, then the clean-up, the merge of small
    regions, the refinement onto creases and, for the automatic K, the part merge and the
    sub-parts; labels of the grid nodes and of the input points with every figure of each step
    in ``stats``.
segment_eigenfunctions_many
    Several K (and ``auto``) of one cloud from one hierarchy, as the benchmark's
    by-segmentation protocol asks.
"""

from __future__ import annotations

import logging
import time
from functools import cached_property
from typing import Sequence

import numpy as np

from ..creases import SMALL_ENCLOSURE, Enclosure, crease_capacities, enclosed_solid, solid_normals
from ..errors import InputError, NumericalError
from ..params import SegmentationParams
from ..radii import surface_scatter
from ..thickness import filled_shape, thickness_channel
from .boundaries import (
    add_regions_to_k,
    add_salient_parts,
    merge_non_part_boundaries,
    refine_boundaries,
    shell_thickness,
)
from .graphs import _renumber, grid_graph, knn_graph
from .hierarchy import _RecursiveSplitter, _min_region_nodes, _pieces_of_mask
from .parts import _pieces_of_labels, coherent_parts, merge_small_regions, split_regions_to_k
from .split_bregman import (
    Progress,
    _normalise,
    initial_labels,
    split_bregman_four_phase,
    split_bregman_two_phase,
)

log = logging.getLogger(__name__)


__all__ = ["auto_modes", "segment_eigenfunctions", "segment_eigenfunctions_many"]


def auto_modes(regions: int | str, k: int, params: SegmentationParams) -> list[int]:
    """The modes ``modes='auto'`` picks (1-based over the non-constant eigenfunctions).

    Rule: Algorithm 1 (2 regions) uses mode 1 and Algorithm 2 (4 regions) modes 1 and
    2, as in the paper; recursive splits with ``regions='auto'`` use the first
    ``max_regions − 1`` modes, at most the ``k − 1`` the eigen stage computed, and so does
    every given K with ``fixed_k='from-auto'`` (the default: K comes from the automatic
    partition); with ``fixed_k='hierarchy'`` a given K uses the first ``max(K − 1, 2)``
    (K − 1 eigenvectors separate K clusters in spectral clustering).
    """
    if params.algorithm == "paper" and regions in (2, 4):
        return [1] if regions == 2 else [1, 2]
    if params.fixed_k == "from-auto":  # a given K comes from the automatic partition: its modes
        regions = "auto"
    want = params.max_regions - 1 if regions == "auto" else max(int(regions) - 1, 2)
    return list(range(1, max(min(want, k - 1), 1) + 1))


def _mode_weights(eigenvalues: np.ndarray, modes: Sequence[int], weighting: str) -> np.ndarray:
    """√(λ_first/λ_j) per mode ('eigenvalue') or ones ('none'); λ_first the smallest positive one used."""
    if weighting == "none":
        return np.ones(len(modes))
    lam = np.asarray(eigenvalues, dtype=np.float64)[list(modes)]
    positive = lam[lam > 0]
    if positive.size == 0:
        return np.ones(len(modes))
    ref = positive.min()
    return np.sqrt(ref / np.maximum(lam, ref))


class _StageContext:
    """What every segmentation of one (density, eigen) pair shares: Ω, the node order, the point map."""

    def __init__(self, dens, eig, seal_leaks: bool = True):
        from scipy.spatial import cKDTree

        self.dens, self.eig = dens, eig
        self.seal_leaks = bool(seal_leaks)  # SegmentationParams.seal_leaks: one value for every request
        grid = eig.grid
        self.omega_index = np.asarray(eig.omega_index, dtype=np.int64)
        if self.omega_index.size == 0:
            raise NumericalError("Ω has no grid nodes: nothing to segment")
        mask = np.zeros(grid.n_nodes, dtype=bool)
        mask[self.omega_index] = True
        self.mask = mask.reshape(grid.shape)
        self.order = np.argsort(self.omega_index, kind="stable")  # eig order -> C order
        coords = grid.node_coordinates(self.omega_index)
        self.points = np.asarray(dens.points, dtype=np.float64)
        _, self.nearest = cKDTree(coords).query(self.points, k=1)
        self.inverse = np.asarray(dens.inverse)
        self.k = int(eig.node_values.shape[1])
        self._graphs: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._capacities: dict[float, np.ndarray | None] = {}
        self._thickness: dict[tuple[int, str, str], tuple[np.ndarray, np.ndarray] | None] = {}
        self._omega_pieces: dict[int, dict] = {}

    def features(self, modes: Sequence[int], weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        raw = np.asarray(self.eig.node_values, dtype=np.float64)[:, list(modes)][self.order]
        feats, rms = _normalise(raw)
        if weights is not None:
            feats = feats * weights
        return feats, rms

    def graph(self, knn: int) -> tuple[np.ndarray, np.ndarray]:
        if knn not in self._graphs:
            self._graphs[knn] = knn_graph(self.points, knn)
        return self._graphs[knn]

    @cached_property
    def node_points(self) -> np.ndarray:
        """How many (distinct) points each node of Ω (C order) is the nearest node of."""
        return np.bincount(self.nearest, minlength=self.omega_index.size)[self.order]

    @cached_property
    def point_nodes(self) -> np.ndarray:
        """The nearest node of Ω of every (distinct) point, as a position in C order."""
        # the label a point takes from the C-order labelling that numbers every node by its position
        return _point_labels(self, np.arange(self.order.size))

    @cached_property
    def node_graph(self) -> tuple[np.ndarray, np.ndarray]:
        """:func:`grid_graph` of Ω (C order of the nodes)."""
        return grid_graph(self.mask)

    @cached_property
    def shell(self) -> float:
        """:func:`shell_thickness` of Ω (the part merge and the sub-parts read lengths and areas off it)."""
        return shell_thickness(self.mask)

    @cached_property
    def pieces(self) -> tuple[np.ndarray, int]:
        """:func:`_pieces_of_mask` of Ω: the recursive splits start from these pieces, and every result
        reports them (:func:`_omega_pieces`)."""
        return _pieces_of_mask(self.mask)

    def omega_pieces(self, params: SegmentationParams) -> dict:
        """:func:`_omega_pieces` for ``params``' ``min_region_fraction``, computed (and warned of) once."""
        min_nodes = _min_region_nodes(params, self.omega_index.size)
        if min_nodes not in self._omega_pieces:
            self._omega_pieces[min_nodes] = _omega_pieces(self.pieces, self.omega_index.size, min_nodes)
        return dict(self._omega_pieces[min_nodes])

    @cached_property
    def enclosure(self) -> Enclosure:
        """:func:`enclosed_solid` of Ω (a leaky shell sealed); a small enclosure left is warned of once."""
        found = enclosed_solid(self.mask, seal=self.seal_leaks)
        if found.solid is not None and found.sealed_radius is None and found.fraction < SMALL_ENCLOSURE:
            log.warning("Ω encloses only %.3g %% of its own nodes: a thin wall, or a closed surface whose shell "
                        "leaks through holes too wide for the balls that seal one; the thickness channel then "
                        "measures little more than the shell, and if a closed shape's parts come out wrong (one "
                        "region holding most points), try thickness_weight 0", 100 * found.fraction)
        return found

    @property
    def solid(self) -> np.ndarray | None:
        """The solid Ω encloses (:attr:`enclosure`); None when it encloses nothing."""
        return self.enclosure.solid

    @property
    def enclosed_fraction(self) -> float:
        """The grid nodes Ω encloses, as a share of Ω's own (0 when it encloses nothing; below
        :data:`~volseg.creases.SMALL_ENCLOSURE` a thin wall, or a shell whose holes no ball sealed)."""
        return self.enclosure.fraction

    @cached_property
    def normals(self) -> np.ndarray | None:
        """:func:`solid_normals` of the solid at the nodes of Ω (C order), for the shape diameter's rays; None
        when Ω encloses no solid."""
        return None if self.solid is None else solid_normals(self.solid, self.mask)

    @cached_property
    def crease_normals(self) -> np.ndarray:
        """:func:`solid_normals` of the filled shape (Ω ∪ solid; Ω alone when it encloses nothing) at the
        nodes of Ω (C order).

        Not the solid's own: where the shell fills a thin part (a leg, a finger) the solid stops
        short of it, its normals there point back at the body along the part's axis and the
        concave crease where the part joins the body is lost; the filled shape's surface is the
        shape's, thin parts included (docs/method.md §7).
        """
        return solid_normals(filled_shape(self.mask, self.solid), self.mask)

    def thickness(self, smoothing: int, measure: str = "local",
                  open_shell: str = "skip") -> tuple[np.ndarray, np.ndarray] | None:
        """:func:`thickness_channel` of Ω (C order) and the thickness; None when there is nothing to measure.

        When Ω encloses no solid the local thickness is Ω's own with ``open_shell="as-filled"``
        (thin walls the noisy shell fills are then measured as the filled parts they are; on an
        open scan it is the shell's), and None with ``"skip"``; the shape diameter needs the
        enclosed solid for its rays and is None either way.
        """
        # where Ω encloses a solid, open_shell changes nothing: one entry serves both values
        key = (int(smoothing), measure, open_shell if self.solid is None else "enclosed")
        if key not in self._thickness:
            if self.solid is None and (measure == "shape-diameter" or open_shell == "skip"):
                self._thickness[key] = None
            else:
                normals = self.normals if measure == "shape-diameter" else None
                self._thickness[key] = thickness_channel(self.solid, self.mask, normals, self.node_graph,
                                                         int(smoothing), measure)
        return self._thickness[key]

    @cached_property
    def scatter(self) -> float:
        """:func:`~volseg.radii.surface_scatter` of the points (``open_shell='auto'`` reads it)."""
        return surface_scatter(self.points)

    def open_shell(self, params: SegmentationParams) -> str:
        """``params.open_shell`` with ``'auto'`` decided: where Ω encloses nothing, ``'as-filled'`` when
        the points scatter off their surface by more than ``open_shell_scatter`` — noise across the
        surface fills thin walls, so the shell is the filled shape — and ``'skip'`` for points on a
        surface, an open scan (docs/method.md §6).  Where Ω encloses a solid the value changes nothing."""
        if params.open_shell != "auto":
            return params.open_shell
        if self.solid is not None:
            return "skip"
        return "as-filled" if self.scatter > params.open_shell_scatter else "skip"

    def nothing_enclosed(self, params: SegmentationParams) -> str:
        """Why the thickness channel, the refinement, the part merge and the sub-parts are left out."""
        if params.open_shell == "auto":
            return (f"the shell encloses nothing and the points lie on a surface (open_shell = 'auto': "
                    f"scatter {self.scatter:.2f} <= {params.open_shell_scatter:g})")
        return "the shell encloses nothing (open_shell = 'skip')"

    def open_shell_stats(self, params: SegmentationParams) -> dict:
        """``enclosed``, and where Ω encloses nothing the ``open_shell`` value used (and with ``'auto'``
        the ``scatter`` it was decided by), for the stats entries."""
        if self.solid is not None:
            info = {"enclosed": True, "enclosed_fraction": self.enclosed_fraction}
            if self.enclosure.sealed_radius is not None:
                info["sealed_radius"] = self.enclosure.sealed_radius
            return info
        info = {"enclosed": False, "open_shell_used": self.open_shell(params)}
        if params.open_shell == "auto":
            info["scatter"] = self.scatter
        return info

    def crease_capacities(self, convex_weight: float, open_shell: str = "skip") -> np.ndarray | None:
        """:func:`crease_capacities` of the node graph with :attr:`crease_normals`; None when Ω encloses no
        solid and ``open_shell`` is ``"skip"``."""
        if self.solid is None and open_shell == "skip":
            return None
        key = float(convex_weight)
        if key not in self._capacities:
            coords = self.eig.grid.node_coordinates(np.flatnonzero(self.mask.ravel()))
            self._capacities[key] = crease_capacities(coords, self.crease_normals, self.node_graph, convex_weight)
        return self._capacities[key]


def _thickness_stats(params: SegmentationParams, reason: str | None = None) -> dict:
    """The ``stats.thickness`` entry before anything was applied (with ``reason``: why it was not)."""
    info = {"enabled": params.thickness_weight > 0, "applied": False, "weight": float(params.thickness_weight),
            "smoothing": int(params.thickness_smoothing), "measure": params.thickness_measure,
            "open_shell": params.open_shell}
    if reason is not None:
        info["reason"] = reason
    return info


def _with_thickness(ctx: _StageContext, params: SegmentationParams, feats: np.ndarray) -> tuple[np.ndarray, dict]:
    """F with the thickness channel appended (weight ``thickness_weight``), and the stats entry."""
    info = _thickness_stats(params)
    if not info["enabled"]:
        return feats, info
    t0 = time.perf_counter()
    found = ctx.thickness(params.thickness_smoothing, params.thickness_measure, ctx.open_shell(params))
    info.update(ctx.open_shell_stats(params))
    if found is None:
        info["reason"] = ("the shell encloses nothing (no solid for the shape diameter's rays)"
                          if params.thickness_measure == "shape-diameter" else
                          ctx.nothing_enclosed(params))
        return feats, info
    channel, diameter = found
    spacing = float(ctx.eig.grid.spacing)
    info.update(applied=True, median_diameter=float(np.median(diameter)) * spacing,
                seconds=time.perf_counter() - t0)
    return np.concatenate([feats, params.thickness_weight * channel[:, None]], axis=1), info


def _check_modes(modes: Sequence[int], k: int) -> None:
    bad = [m for m in modes if m < 1 or m >= k]
    if bad:
        raise InputError(
            f"modes {bad} not available: the eigen stage computed modes 1..{k - 1}",
            code="invalid_parameters",
            where="segmentation.modes",
        )


def _refine(ctx: "_StageContext", params: SegmentationParams, labels: np.ndarray):
    """Boundaries on creases (:func:`refine_boundaries`) on Ω's grid graph; renumbered labels, stats entry."""
    t0 = time.perf_counter()
    info = {"enabled": bool(params.refine), "applied": False, "pairs": 0, "moved_nodes": 0,
            "hops": int(params.refine_hops)}
    if not params.refine or labels.max(initial=0) < 1:
        return labels, info
    info.update(ctx.open_shell_stats(params))
    capacities = ctx.crease_capacities(params.refine_convex_weight, ctx.open_shell(params))
    if capacities is None:
        info["reason"] = ctx.nothing_enclosed(params)
        return labels, info
    refined, moved = refine_boundaries(labels, ctx.node_graph, capacities, params.refine_hops)
    refined, _ = _renumber(refined)
    info.update(applied=True, pairs=moved["pairs"], moved_nodes=moved["moved"], seconds=time.perf_counter() - t0)
    return refined, info


def _merge_parts(ctx: "_StageContext", params: SegmentationParams, labels: np.ndarray):
    """:func:`merge_non_part_boundaries` for ``regions='auto'`` (after the refinement); labels, stats entry."""
    info = {"enabled": bool(params.part_merge) and params.regions == "auto", "applied": False, "merged": 0}
    if not info["enabled"] or labels.max(initial=0) < 1:
        return labels, info
    t0 = time.perf_counter()
    capacities = ctx.crease_capacities(params.refine_convex_weight, ctx.open_shell(params))
    found = ctx.thickness(params.thickness_smoothing, "local", ctx.open_shell(params))
    if capacities is None or found is None:
        info["reason"] = ctx.nothing_enclosed(params)
        return labels, info
    merged, stats = merge_non_part_boundaries(
        labels, ctx.node_graph, capacities, found[1], ctx.shell,
        params.part_merge_crease, params.part_merge_thickness_ratio, params.part_merge_width)
    info.update(applied=True, merged=stats["merged"], pairs=stats["pairs"], seconds=time.perf_counter() - t0)
    return merged, info


def _add_sub_parts(ctx: "_StageContext", params: SegmentationParams, labels: np.ndarray,
                   deep: np.ndarray | None):
    """:func:`add_salient_parts` for ``regions='auto'`` (after the part merge); labels, stats entry.

    ``deep`` is the hierarchy's partition at ``sub_part_split_threshold`` /
    ``sub_part_max_regions``, refined onto the creases like the automatic partition
    (:func:`_refined`; None: not computed, nothing to add).
    """
    info = {"enabled": bool(params.sub_parts) and params.regions == "auto", "applied": False, "added": 0}
    if not info["enabled"]:
        return labels, info
    t0 = time.perf_counter()
    capacities = ctx.crease_capacities(params.refine_convex_weight, ctx.open_shell(params))
    if capacities is None:
        info["reason"] = ctx.nothing_enclosed(params)
        return labels, info
    if deep is None:  # the caller split no further (it does whenever there are capacities)
        return labels, info
    info["deep_regions"] = int(deep.max()) + 1
    added, stats = add_salient_parts(labels, deep, ctx.node_graph, capacities, ctx.shell,
                                     params.sub_part_crease, params.sub_part_width)
    info.update(applied=True, added=stats["added"], parts=stats["parts"], seconds=time.perf_counter() - t0)
    return added, info


def _omega_pieces(pieces: tuple[np.ndarray, int], n: int, min_nodes: int) -> dict:
    """How many pieces Ω falls into, and how many are large enough to be regions of their own.

    Recursive splits start from the pieces of at least ``min_region_fraction`` of Ω's nodes
    (smaller ones go with the largest), so no region spans two of them; with Algorithms 1/2
    the level sets see them only through the eigenfunctions (a constant on each piece).  Where
    the cloud is one object, pieces mean gaps in its sampling wider than the points'
    Gaussians reach (PSB Bearing 353: vertices on the rims of cylinders only, 14 pieces), so
    a job says so instead of returning regions that follow the gaps without a word.

    ``pieces`` is :func:`_pieces_of_mask` of Ω, ``n`` its number of nodes, ``min_nodes``
    :func:`_min_region_nodes` of the parameters.
    """
    comp, count = pieces
    sizes = np.bincount(comp, minlength=count)
    info = {
        "pieces": int(count),
        "pieces_as_regions": int(max(np.count_nonzero(sizes >= min_nodes), 1)),
        "largest_fraction": float(sizes.max() / n) if count else 0.0,
    }
    if info["pieces_as_regions"] > 1:
        log.warning(
            "Ω falls into %d pieces (%d of at least %d nodes, the largest %.0f %% of Ω); on a single object "
            "this means gaps in the sampling wider than the points' Gaussians reach",
            info["pieces"], info["pieces_as_regions"], min_nodes, 100 * info["largest_fraction"])
    return info


def _refined(ctx: _StageContext, params: SegmentationParams, codes: np.ndarray) -> np.ndarray:
    """Node codes (C order) renumbered and refined onto the creases (:func:`_refine`), without its stats."""
    return _refine(ctx, params, _renumber(codes)[0])[0]


def _in_eigen_order(ctx: _StageContext, sorted_labels: np.ndarray) -> np.ndarray:
    """Node labels (C order) → the same labels in the order of ``eig.omega_index``."""
    node_labels = np.empty_like(sorted_labels)
    node_labels[ctx.order] = sorted_labels
    return node_labels


def _point_labels(ctx: _StageContext, sorted_labels: np.ndarray) -> np.ndarray:
    """Node labels (C order) → the label of every distinct point (that of its nearest node of Ω)."""
    return _in_eigen_order(ctx, sorted_labels)[ctx.nearest].astype(np.int64)


def _merge_small(ctx: _StageContext, params: SegmentationParams, sorted_labels: np.ndarray,
                 point_labels: np.ndarray | None = None):
    """:func:`merge_small_regions` with the parameters' ``min_region_points`` on Ω's and the clean-up's
    graphs; the points' labels are those of their nearest nodes unless given."""
    if point_labels is None:
        point_labels = _point_labels(ctx, sorted_labels)
    return merge_small_regions(sorted_labels, point_labels, ctx.node_graph, ctx.graph(params.cleanup_knn),
                               params.min_region_points)


def _revise(ctx: _StageContext, params: SegmentationParams, codes: np.ndarray, deep: np.ndarray | None = None):
    """Node codes (C order) → the labels that go to the points: renumbered, refined onto the creases,
    with ``regions='auto'`` part-merged and with the sub-parts added (from ``deep``, the refined deeper
    partition), and without regions of fewer than ``min_region_points`` points (so that the automatic
    count, from which a given K starts, counts no such region); the four stats entries."""
    sorted_labels, _ = _renumber(codes)
    sorted_labels, refine = _refine(ctx, params, sorted_labels)
    sorted_labels, part_merge = _merge_parts(ctx, params, sorted_labels)
    sorted_labels, sub_parts = _add_sub_parts(ctx, params, sorted_labels, deep)
    sorted_labels, _, small = _merge_small(ctx, params, sorted_labels)
    return sorted_labels, refine, part_merge, sub_parts, small


#: the counts of :func:`merge_small_regions`'s info (``min_points`` is a setting, not a count)
_SMALL_REGION_COUNTS = ("merged", "merged_points", "merged_nodes")


def _summed(first: dict, then: dict, keys: Sequence[str]) -> dict:
    """``first`` with the counts ``keys`` of a stage run twice added up (``then`` the second run's)."""
    return {**first, **{key: first[key] + then[key] for key in keys}}


#: how often :func:`_finish` splits back to a given K when the clean-up after a split back left a
#: region short of ``min_region_points`` and the merge of small regions took it again
_SPLIT_BACK_ROUNDS = 3


def _regions_short(params: SegmentationParams, n_regions: int, phases: int | None,
                   merged_last: bool = False) -> dict | None:
    """Why a given K came out with fewer regions (``stats.regions_short``); None when it did not.

    ``phases`` is the number of phases Algorithm 1 or 2 left non-empty (None for recursive
    splits, which split back to K where the clean-up took regions, see :func:`split_regions_to_k`).
    ``merged_last``: the split back's last round ended with the merge of a small region, which the
    rounds did not make good (:data:`_SPLIT_BACK_ROUNDS`), so that merge, not the split back, has
    the last word.
    """
    if params.regions == "auto" or n_regions >= int(params.regions):
        return None
    k = int(params.regions)
    if phases is not None and phases < k:
        reason = (f"Algorithm {1 if k == 2 else 2} left {k - phases} of its {k} phases empty "
                  "(the paper's algorithms are not split back to K; algorithm 'recursive' is)")
    elif phases is not None:
        reason = "the clean-up and the merge of small regions took what Algorithms 1/2 made"
    elif merged_last:
        reason = (f"the clean-up after {_SPLIT_BACK_ROUNDS} rounds of splitting back left a region of fewer than "
                  f"{params.min_region_points} points (min_region_points), which was merged")
    else:
        # the split back to K (split_regions_to_k) decides last, and it is bound by min_region_points only
        reason = (f"no region could be split further into parts of at least {params.min_region_points} points "
                  "(min_region_points)")
    return {"requested": k, "found": int(n_regions), "reason": reason}


def _finish(
    ctx: _StageContext,
    params: SegmentationParams,
    codes: np.ndarray,
    feats: np.ndarray,
    rms: np.ndarray,
    modes: list[int],
    solve: dict,
    seconds: dict,
    revised: tuple | None = None,
):
    """Node codes (C order) → SegmentationResult: renumbering, points, coherent parts, stats.

    ``revised`` is :func:`_revise`'s result when the caller has it already (a given K taken
    from the automatic partition, ``fixed_k='from-auto'``); ``codes`` is then not used.
    """
    from ..pipeline import SegmentationResult

    t0 = time.perf_counter()
    # Algorithms 1/2 may leave a phase empty; counted before the renumbering drops it
    phases = int(np.unique(codes).size) if solve["algorithm"] == "paper" else None
    if revised is None:
        revised = _revise(ctx, params, codes)
    sorted_labels, refine, part_merge, sub_parts, small_before = revised
    distinct = _point_labels(ctx, sorted_labels)
    graph = ctx.graph(params.cleanup_knn)
    min_points = int(np.ceil(params.cleanup_fraction * distinct.size))
    cleaning = params.cleanup and min_points > 1

    def clean(labels: np.ndarray):
        return coherent_parts(labels, graph, min_points, islands_only=params.cleanup_scope == "islands")

    if cleaning:
        distinct, cleanup = clean(distinct)
    else:
        count, _ = _pieces_of_labels(distinct.size, graph[0], graph[1], distinct)
        cleanup = {"merged_pieces": 0, "merged_points": 0, "pieces": int(count), "rounds": 0, "min_points": 0}
    cleanup["enabled"] = bool(params.cleanup)
    cleanup["knn"] = int(params.cleanup_knn)
    cleanup["scope"] = params.cleanup_scope
    # the clean-up can leave a region that was scattered in pieces smaller than min_region_points
    sorted_labels, distinct, small_after = _merge_small(ctx, params, sorted_labels, distinct)
    merged_last = False  # whether the last word on a given K was the merge of small regions
    if solve["algorithm"] == "recursive" and params.regions != "auto":
        final_splits = 0
        for _ in range(_SPLIT_BACK_ROUNDS):
            if sorted_labels.max() + 1 >= params.regions:
                break
            # what the clean-up and the merge of small regions took from a given K, split back
            sorted_labels, distinct, splits = split_regions_to_k(
                sorted_labels, distinct, ctx.point_nodes, feats, ctx.node_graph, int(params.regions),
                params.min_region_points)
            final_splits += splits
            merged_last = False  # the split back has the last word, unless the merge below takes a region
            if not (splits and cleaning):
                break
            # the points of a region split back go with their nearest nodes, and a few of them can lie
            # apart from the rest on the points' graph: the clean-up once more, for those
            distinct, again = clean(distinct)
            cleanup = dict(_summed(cleanup, again, ("merged_pieces", "merged_points", "rounds")),
                           pieces=again["pieces"])
            # and should that leave a region short of min_region_points, it is merged as before, and
            # the split back has another go at the region it took
            sorted_labels, distinct, small_last = _merge_small(ctx, params, sorted_labels, distinct)
            small_after = _summed(small_after, small_last, _SMALL_REGION_COUNTS)
            merged_last = small_last["merged"] > 0
            if not merged_last:
                break
        solve = dict(solve, fixed_k=dict(solve.get("fixed_k") or {}, final_splits=final_splits))
    small_regions = _summed(small_before, small_after, _SMALL_REGION_COUNTS)
    node_labels = _in_eigen_order(ctx, sorted_labels)
    n_regions = int(sorted_labels.max()) + 1
    n_pieces, piece = _pieces_of_labels(distinct.size, graph[0], graph[1], distinct)
    labels = distinct[ctx.inverse].astype(np.int32)
    t1 = time.perf_counter()

    node_counts = np.bincount(sorted_labels, minlength=n_regions)
    point_counts = np.bincount(labels, minlength=n_regions)
    first_piece = np.zeros(int(piece.max()) + 1 if piece.size else 0, dtype=np.int64)
    first_piece[piece] = distinct
    parts_per_region = np.bincount(first_piece, minlength=n_regions)
    regions = []
    for r in range(n_regions):
        sel = sorted_labels == r
        regions.append(
            {
                "label": r,
                "points": int(point_counts[r]),
                "nodes": int(node_counts[r]),
                "parts": int(parts_per_region[r]),
                "mean_F": [float(v) for v in feats[sel].mean(axis=0)],
            }
        )
    short = _regions_short(params, n_regions, phases, merged_last)
    if short is not None:
        log.warning("segmentation: %d of the %d regions asked for: %s", n_regions, params.regions, short["reason"])
    stats = {
        "nodes": int(ctx.omega_index.size),
        "regions_requested": params.regions,
        "regions_found": n_regions,
        "regions_short": short,
        "regions_with_points": int(np.count_nonzero(point_counts)),
        "parts": int(n_pieces),
        "small_regions": small_regions,
        "algorithm": solve["algorithm"],
        "mode_rms": [float(v) for v in rms],
        "cleanup": cleanup,
        "refine": refine,
        "part_merge": part_merge,
        "sub_parts": sub_parts,
        "omega_pieces": ctx.omega_pieces(params),
        **{key: value for key, value in solve.items() if key not in ("algorithm", "energies", "iterations", "stop_reason")},
        **seconds,
        "seconds_map": t1 - t0,
    }
    stats["seconds"] = sum(v for key, v in stats.items() if key.startswith("seconds_") and key != "seconds_per_iteration")
    log.info(
        "segmentation: %d regions (%d below %d points merged), %d parts (%d pieces / %d points merged), "
        "%d iterations (%s), %.3f s",
        n_regions,
        small_regions["merged"],
        small_regions["min_points"],
        n_pieces,
        cleanup["merged_pieces"],
        cleanup["merged_points"],
        solve["iterations"],
        solve["stop_reason"],
        stats["seconds"],
    )
    return SegmentationResult(
        labels=labels,
        node_labels=node_labels.astype(np.int32),
        energies=np.asarray(solve["energies"], dtype=np.float64),
        iterations=int(solve["iterations"]),
        stop_reason=str(solve["stop_reason"]),
        regions=regions,
        modes=list(modes),
        stats=stats,
    )


def _split_on(splitter: _RecursiveSplitter, states: list, gains: list, counts: list, target: int, auto: bool,
              max_regions: int, threshold: float) -> None:
    """:meth:`_RecursiveSplitter.run` on from where the hierarchy stopped (its last state is the new run's
    first), the new states, gains and region counts appended to one greedy sequence's lists."""
    more, more_gains, _ = splitter.run(target, auto, max_regions, threshold)
    states += more[1:]
    gains += more_gains
    counts += [int(np.unique(s).size) for s in more[1:]]


def _deep_state(splitter: _RecursiveSplitter, states: list, gains: list, counts: list,
                params: SegmentationParams) -> np.ndarray:
    """The hierarchy's partition where the automatic rule would stop with ``sub_part_split_threshold``
    and ``sub_part_max_regions``: the first state with that many regions or whose best split gains
    less than that fraction of the data term.  ``states``, ``gains`` and ``counts`` (one greedy
    sequence) are extended in place when the splitter has not yet gone that deep."""
    limit = splitter.data_weight * splitter.total_sse * params.sub_part_split_threshold

    def first() -> int | None:
        for j, count in enumerate(counts):
            if count >= params.sub_part_max_regions or (j < len(gains) and gains[j] < limit):
                return j
        return None

    found = first()
    if found is None:
        _split_on(splitter, states, gains, counts, 1, True, params.sub_part_max_regions,
                  params.sub_part_split_threshold)
        found = first()
    return states[len(states) - 1 if found is None else found]


def _fixed_k_from_auto(ctx: _StageContext, splitter: _RecursiveSplitter, automatic: tuple,
                       deeper: np.ndarray | None, capacities: np.ndarray | None, k: int, min_points: int = 0):
    """K regions from the automatic partition (``fixed_k='from-auto'``): :func:`_revise`'s tuple and the stats.

    ``automatic`` is the automatic partition as :func:`_revise` returned it.  Fewer regions:
    :meth:`_RecursiveSplitter.merge_to` of it (adjacent pairs, least energy increase first);
    more: :func:`add_regions_to_k` with the refined ``deeper`` partition.  The tuple is None
    (the caller takes the hierarchy's partition at K) where more regions are wanted and there
    are no creases to rank by or the deeper partition cannot give K.
    """
    labels = automatic[0]
    k_auto = int(labels.max()) + 1
    info = {"mode": "from-auto", "auto_regions": k_auto, "merged": 0, "added": 0, "fallback": None}
    if k < k_auto:
        merged, info["merged"] = splitter.merge_to(labels, k)
        return (_renumber(merged)[0], *automatic[1:]), info
    if k == k_auto:
        return automatic, info
    if capacities is None or deeper is None:
        info["fallback"] = "no creases to rank the deeper regions by (the shell encloses nothing)"
        return None, info
    refined, added = add_regions_to_k(labels, deeper, ctx.node_graph, capacities, k, ctx.node_points, min_points)
    if int(refined.max()) + 1 < k:
        info["fallback"] = f"the deeper partition gives {int(refined.max()) + 1} regions, not {k}"
        return None, info
    info["added"] = added["added"]
    return (refined, *automatic[1:]), info


def segment_eigenfunctions_many(
    dens,
    eig,
    params: SegmentationParams,
    regions: Sequence[int | str],
    progress: Progress | None = None,
) -> list:
    """Segmentations of one eigen stage for several region counts, sharing the work.

    Every requested count is segmented as :func:`segment_eigenfunctions` would with
    ``params.model_copy(update={'regions': r})``; the requests served by recursive
    splits with the same modes share one run of the splitting (each K is a partition
    of the same greedy hierarchy, brought to exactly K by merges if a split made more
    pieces), and all share the map from points to nodes and the k-nearest-neighbour
    graph of the clean-up.

    Parameters
    ----------
    dens, eig : DensityResult, EigenResult
    params : SegmentationParams
        Everything but ``regions``.
    regions : sequence of int or 'auto'
    progress : callable, optional

    Returns
    -------
    list of SegmentationResult, one per entry of ``regions``.
    """
    report = progress if progress is not None else (lambda f, m: None)
    ctx = _StageContext(dens, eig, seal_leaks=params.seal_leaks)
    requests = [params.model_copy(update={"regions": r}) for r in regions]
    results: list = [None] * len(requests)
    groups: dict[tuple, list[int]] = {}
    paper: list[tuple[int, list[int]]] = []
    for i, p in enumerate(requests):
        modes = p.effective_modes if p.modes != "auto" else auto_modes(p.regions, ctx.k, p)
        _check_modes(modes, ctx.k)
        if p.uses_paper_algorithm:
            paper.append((i, modes))
        else:
            groups.setdefault(tuple(modes), []).append(i)
    n_tasks = len(paper) + len(groups)

    def part(task: int) -> Progress:  # progress of one task within its share of [0, 0.95]
        lo, width = 0.95 * task / n_tasks, 0.95 / n_tasks
        return lambda f, m: report(lo + width * min(max(f, 0.0), 1.0), m)

    for task, (i, modes) in enumerate(paper):
        results[i] = _paper_segmentation(ctx, requests[i], modes, part(task))
    for gi, (modes, members) in enumerate(groups.items()):
        t0 = time.perf_counter()
        p0 = requests[members[0]]
        weights = _mode_weights(eig.eigenvalues, modes, p0.mode_weighting)
        feats, rms = ctx.features(modes, weights)
        feats, thickness = _with_thickness(ctx, p0, feats)
        # merges back to K weigh the eigenfunctions only: a thin connector between two parts lies
        # between them in the eigenfunctions but far from both in thickness, and with the thickness
        # channel counted it would outlive a merge of the two parts it joins
        merge_columns = len(modes) if thickness["applied"] else None
        splitter = _RecursiveSplitter(feats, ctx.mask, np.asarray(dens.phi, dtype=np.float64), p0, merge_columns,
                                      ctx.node_graph, ctx.pieces)
        fixed = [int(requests[i].regions) for i in members if requests[i].regions != "auto"]
        auto = any(requests[i].regions == "auto" for i in members)
        from_auto = bool(fixed) and p0.fixed_k == "from-auto"  # a given K from the automatic partition
        states, gains, auto_state = splitter.run(
            max(fixed, default=1),
            auto or from_auto,
            p0.max_regions,
            p0.split_threshold,
            progress=part(len(paper) + gi),
        )
        counts = [int(np.unique(s).size) for s in states]
        capacities = ctx.crease_capacities(p0.refine_convex_weight, ctx.open_shell(p0))
        deep_codes, deep = None, None  # the sub-parts' deeper partition, and refined (once, for both uses)
        if (auto or from_auto) and p0.sub_parts and capacities is not None:
            deep_codes = _deep_state(splitter, states, gains, counts, p0)
            deep = _refined(ctx, p0, deep_codes)
        automatic = None  # regions='auto' as _finish takes it (revised), the merges that made it, its state
        if auto or from_auto:
            s_auto = int(auto_state)
            auto_codes, auto_merges = splitter.merge_to(states[s_auto], min(counts[s_auto], p0.max_regions))
            automatic = (_revise(ctx, p0.model_copy(update={"regions": "auto"}), auto_codes, deep),
                         auto_merges, s_auto)
        deeper = None  # the deeper partition (refined) that regions above the automatic count come from
        if from_auto and capacities is not None and max(fixed) > int(automatic[0][0].max()) + 1:
            wide = p0.model_copy(update={"sub_part_max_regions": max(p0.sub_part_max_regions, max(fixed))})
            deep_k = _deep_state(splitter, states, gains, counts, wide)
            if np.unique(deep_k).size < max(fixed):  # the gain rule stopped it short of K: split on to K
                _split_on(splitter, states, gains, counts, max(fixed), False, p0.max_regions, p0.split_threshold)
                deep_k = states[-1]
            deeper = deep if deep_k is deep_codes else _refined(ctx, p0, deep_k)
        t1 = time.perf_counter()
        energy = splitter.total_sse - np.concatenate([[0.0], np.cumsum(gains)])
        for i in members:
            t2 = time.perf_counter()
            p = requests[i]
            codes, revised, fixed_k = None, None, None
            if p.regions == "auto":
                revised, merges, s = automatic
                reason = "auto"
            elif from_auto:
                revised, fixed_k = _fixed_k_from_auto(ctx, splitter, automatic[0], deeper, capacities,
                                                      int(p.regions), p.min_region_points)
                merges, s = fixed_k["merged"], automatic[2]
                reason = "regions"
            if revised is None:  # the hierarchy's own partition at K
                target = int(p.regions)
                reachable = [j for j, c in enumerate(counts) if c >= target]
                s = reachable[0] if reachable else len(states) - 1
                reason = "regions" if reachable else "no_split"
                codes, merges = splitter.merge_to(states[s], target)
            solve = {
                "algorithm": "recursive",
                "energies": energy[: s + 1],
                "iterations": splitter.iterations,
                "split_solves": splitter.solved,
                "stop_reason": reason,
                "splits": s,
                "merges": merges,
                "split_gains": [float(g / splitter.total_sse) for g in gains[:s]],
                "mode_weights": [float(w) for w in weights],
                "thickness": thickness,
            }
            if p.regions != "auto":
                solve["fixed_k"] = fixed_k or {"mode": p.fixed_k}
            seconds = {"seconds_solve": (t1 - t0) / len(members), "seconds_merge": time.perf_counter() - t2}
            results[i] = _finish(ctx, p, codes, feats, rms, list(modes), solve, seconds, revised=revised)
    report(1.0, "segmentation done")
    return results


def _paper_segmentation(ctx: _StageContext, params: SegmentationParams, modes: list[int], report: Progress):
    """Algorithm 1 (2 regions) or 2 (4 regions) on the whole of Ω."""
    t0 = time.perf_counter()
    feats, rms = ctx.features(modes)
    weights = params.weights if params.weights is not None else [1.0] * params.regions
    report(0.02, "initial partition")
    init = initial_labels(feats, params.regions, params.init, ctx.mask)
    t1 = time.perf_counter()
    solver = split_bregman_two_phase if params.regions == 2 else split_bregman_four_phase
    codes, _psi, hist = solver(
        feats,
        ctx.mask,
        ctx.dens.phi,
        weights=weights,
        mu=params.mu,
        tol=params.tol,
        max_iter=params.max_iter,
        stable_iter=params.stable_iter,
        init_labels=init,
        boundary=params.boundary,
        return_history=True,
        progress=lambda f, m: report(0.05 + 0.85 * f, m),
    )
    t2 = time.perf_counter()
    solve = {
        "algorithm": "paper",
        "energies": hist["energies"],
        "iterations": int(hist["iterations"]),
        "stop_reason": str(hist["stop_reason"]),
        "thickness": _thickness_stats(params, "Algorithms 1 and 2 segment the eigenfunctions only (the paper)"),
    }
    seconds = {
        "seconds_init": t1 - t0,
        "seconds_solve": t2 - t1,
        "seconds_per_iteration": (t2 - t1) / max(hist["iterations"], 1),
    }
    return _finish(ctx, params, codes, feats, rms, modes, solve, seconds)


def segment_eigenfunctions(
    dens, eig, params: SegmentationParams = SegmentationParams(), progress: Progress | None = None
):
    """Segment Ω by the chosen eigenfunctions and label every input point (paper §4).

    Parameters
    ----------
    dens : volseg.pipeline.DensityResult
        Stage 1: φ on the grid, the distinct points and the map to input order.
    eig : volseg.pipeline.EigenResult
        Stage 2: ``node_values[:, j]`` is eigenfunction j at the nodes
        ``omega_index`` of Ω (j = 0 the constant mode).
    params : SegmentationParams
        ``regions`` (2 → Algorithm 1, 4 → Algorithm 2, any other K or 'auto' →
        recursive two-region splits, see :class:`_RecursiveSplitter`), ``modes``
        (1-based over the non-constant eigenfunctions: mode m is column m; 'auto' →
        :func:`auto_modes`), ``weights``, ``mu``, ``tol``, ``max_iter``,
        ``stable_iter``, ``init``, ``boundary``, the clean-up options.
    progress : callable, optional
        ``progress(fraction, message)`` with fraction in [0, 1].

    Returns
    -------
    SegmentationResult
        ``node_labels`` per node of Ω and ``labels`` per input point (input order),
        0..R−1 with 0 the largest region by node count (empty regions dropped);
        ``regions`` [{label, points, nodes, parts, mean_F}] with ``points`` counted
        after the clean-up, ``parts`` the connected pieces of the label on the
        points' k-nearest-neighbour graph and ``mean_F`` the region mean of the
        (normalised, weighted) modes, and of the thickness channel last when it was
        applied; ``energies``, ``iterations``, ``stop_reason``
        ('tol', 'stable_labels', 'max_iter' for Algorithms 1/2; 'regions', 'auto' or
        'no_split' for recursive splits), ``modes`` and ``stats`` (seconds, sizes,
        ``cleanup`` = {merged_pieces, merged_points, pieces, min_points, scope, …},
        ``refine``, ``thickness`` = {enabled, applied, weight, smoothing, measure,
        median_diameter | reason}, ``parts``).

    Notes
    -----
    Ω is taken from ``eig.omega_index`` (the nodes the eigenfunctions are sampled
    at), the normal of the Neumann condition from ``dens.phi``.  An input point
    takes the label of the grid node of Ω nearest to it (Euclidean distance,
    ``scipy.spatial.cKDTree``) — the paper's voxel-to-vertex correspondence; the
    distinct points are looked up once and the labels spread to duplicates through
    ``dens.inverse``.  Then, with ``cleanup`` (default), the coherent-parts clean-up
    (:func:`coherent_parts`) runs on the k-nearest-neighbour graph of the distinct
    points; ``node_labels`` are the solver's, before it.
    """
    report = progress if progress is not None else (lambda f, m: None)
    return segment_eigenfunctions_many(dens, eig, params, [params.regions], progress=report)[0]
