"""Segmentation of Ω by the vectorial piecewise-constant Mumford–Shah model (paper §4), and the
stages that make its regions parts.

Modules, in the order the segmentation stage uses them:

``split_bregman``
    The paper's Algorithms 1 and 2 (eqs. 15–45): the discrete operator with its Neumann
    extension, the split Bregman solver and the initial labels.
``hierarchy``
    Any number of regions: recursive two-region splits, the next one chosen by energy.
``parts``
    Coherent parts on the points, small regions merged, a given K split back to.
``boundaries``
    Boundaries moved onto concave creases, the part merge and the sub-parts of the automatic K,
    a given K above the automatic count.
``stage``
    The pipeline's segmentation stage (``segment_eigenfunctions``): modes → features →
    algorithm → labels of the grid nodes and of the input points.
``graphs``
    The grid and k-nearest-neighbour graphs they share.

The public functions of all of them are importable from here.
"""

from .split_bregman import split_bregman_two_phase, split_bregman_four_phase, initial_labels
from .parts import coherent_parts, merge_small_regions, split_regions_to_k
from .boundaries import (
    add_regions_to_k,
    add_salient_parts,
    merge_non_part_boundaries,
    refine_boundaries,
    shell_thickness,
)
from .stage import auto_modes, segment_eigenfunctions, segment_eigenfunctions_many
from .graphs import grid_graph, knn_graph

__all__ = [
    "split_bregman_two_phase",
    "split_bregman_four_phase",
    "initial_labels",
    "coherent_parts",
    "merge_small_regions",
    "split_regions_to_k",
    "refine_boundaries",
    "merge_non_part_boundaries",
    "add_salient_parts",
    "add_regions_to_k",
    "shell_thickness",
    "auto_modes",
    "segment_eigenfunctions",
    "segment_eigenfunctions_many",
    "grid_graph",
    "knn_graph",
]
