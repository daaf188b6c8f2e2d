"""Parameters of the three stages, as pydantic models.

One set of models serves the command line, the Python API and the REST API's job
spec, so a parameter has one name, one default, one range and one explanation
everywhere.  Every model forbids unknown fields: a misspelt parameter is an error,
not a silently ignored default.

The stages and their keys (see ``volseg.pipeline``):

* density  <- ``DensityParams`` + ``GridParams``   (radii, φ on the grid)
* eigen    <- ``EigenParams``                      (basis, matrices, eigenpairs)
* segment  <- ``SegmentationParams``               (split Bregman, labels)
"""

from __future__ import annotations

import hashlib
import json
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from pydantic_core import PydanticCustomError

#: b0 of Liu, Chen & Lu (2015), the blobbyness that suits atoms of proteins.
B0_DEFAULT = 0.3875
#: Mean distance between an atom and its neighbours used to rescale b0 to a point
#: cloud (the paper does not print its value).  What matters is the product
#: b·r̄² = b0·d_atoms²: with 2.0 it is 1.55, which gives a smooth field (each
#: Gaussian's σ ≈ 0.57 r̄) and a shell Ω about 2.4 r̄ thick.  See docs/method.md.
D_ATOMS_DEFAULT = 2.0


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    def canonical_json(self) -> str:
        """JSON with sorted keys and every default spelt out (hash input)."""
        return json.dumps(self.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))


class DensityParams(_Model):
    """Radii of the points and the Gaussian density φ (paper §3.1, eq. 6)."""

    radii: Literal["knn", "delaunay"] = Field(
        "knn",
        description="How the radius r_i of each point is estimated: 'knn' = mean distance to its k nearest "
        "neighbours (default: fast, and exactly invariant under permutation, translation and rotation); "
        "'delaunay' = mean distance to its Voronoi (Delaunay) neighbours with long edges across hollow "
        "insides dropped (the paper's rule, made robust; on surface samples the local Delaunay edges are "
        "ill-conditioned, so r_i depends on the input order — see docs/method.md).",
    )
    knn: int = Field(8, ge=3, le=64, description="k of the k-nearest-neighbour radius estimate.")
    long_edge_factor: float = Field(
        2.0,
        gt=1.0,
        le=20.0,
        description="A Delaunay edge of point i counts as a neighbour edge only if it is at most this many "
        "times the median distance from i to its 6 nearest neighbours (drops edges across the inside).",
    )
    b0: float = Field(B0_DEFAULT, gt=0, le=100, description="Blobbyness b0 of the protein model (eq. 6).")
    d_atoms: float = Field(
        D_ATOMS_DEFAULT,
        gt=0,
        le=100,
        description="Mean neighbour distance of atoms (Å) used to rescale b0: b = (d_atoms / r̄)² b0, r̄ the "
        "mean radius of the points.",
    )
    b: float | None = Field(
        None,
        gt=0,
        description="Blobbyness b itself, in 1/length² of the input's unit; overrides b0 and d_atoms.",
    )
    cutoff: float = Field(
        1e-6,
        gt=0,
        lt=1e-1,
        description="Each Gaussian is evaluated only where it exceeds this value (the level of Ω is 1).",
    )


class GridParams(_Model):
    """The rectilinear grid that carries φ, the B-splines and ψ."""

    spacing: float | None = Field(
        None, gt=0, description="Grid spacing h in the input's length unit (overrides the others)."
    )
    resolution: int | None = Field(
        None,
        ge=8,
        le=1024,
        description="Number of cells along the longest side of the padded bounding box.",
    )
    spacing_factor: float = Field(
        0.85,
        gt=0.1,
        le=10.0,
        description="Default spacing = this factor times the mean radius r̄ of the points; 0.85 gives a "
        "typical scan about 2.5 grid nodes in Ω per input point (Stanford Bunny 2.51, its res2 decimation "
        "2.61; the paper's Bunny had 2.76).",
    )
    max_nodes: int = Field(
        60_000_000,
        ge=1000,
        description="Refuse grids with more nodes than this (the whole box, not only Ω).",
    )

    @model_validator(mode="after")
    def _one_way(self) -> "GridParams":
        if self.spacing is not None and self.resolution is not None:
            raise ValueError("give at most one of 'spacing' and 'resolution'")
        return self


#: Level measure of the 'volseg' operator (EigenParams.level_measure), chosen on the PSB models
#: (docs/method.md §3, docs/evaluation.md).
LEVEL_MEASURE_DEFAULT = "log"
#: ε of the 'volseg' operator by level measure (EigenParams.normal_weight).
NORMAL_WEIGHT_DEFAULT = {"phi": 0.1, "log": 0.3}


class EigenParams(_Model):
    """Basis, operator and eigensolver (paper §3.2, eqs. 9–14)."""

    k: int = Field(10, ge=2, le=64, description="Number of eigenpairs, the constant λ0 = 0 included.")
    operator: Literal["volseg", "paper"] = Field(
        "volseg",
        description="'volseg': B-splines that reproduce constants on Ω (extended B-splines) and a "
        "normal-derivative term of weight normal_weight; 'paper': one B-spline per node inside Ω and the "
        "purely tangential stiffness, exactly as printed (non-constant first mode, through-thickness "
        "modes; kept for comparison).",
    )
    normal_weight: float | None = Field(
        None,
        ge=0,
        le=10,
        description="ε of the stiffness term ε∫(n·∇f)(n·∇h)‖∇φ‖ that lifts through-thickness modes; "
        "default for 'volseg' 0.3 with level_measure 'log' (0.1 with 'phi'), 0 for 'paper'.",
    )
    level_measure: Literal["phi", "log"] | None = Field(
        None,
        description="How the level sets of φ in Ω are weighted: 'phi' = the paper's ‖∇φ‖ dx (every "
        "level φ = c, c ≥ 1, counts alike — on irregular samples the levels near the e^(b r²) peaks of "
        "sparse points dominate); 'log' = ‖∇ log φ‖ dx (levels alike in log φ).  Same Ω, same level "
        "sets, same tangential operator.  Default: LEVEL_MEASURE_DEFAULT for 'volseg', 'phi' for 'paper'.",
    )
    quadrature: int = Field(3, ge=2, le=5, description="Gauss points per axis and cell.")
    solver: Literal[
        "auto", "lobpcg-pardiso", "arpack-pardiso", "lobpcg-cholmod", "arpack-cholmod", "lobpcg-amg", "scipy"
    ] = Field(
        "auto",
        description="Eigensolver: 'lobpcg-pardiso' / 'lobpcg-cholmod' = block LOBPCG preconditioned by a "
        "direct factor (MKL PARDISO or CHOLMOD) of the shifted operator; 'arpack-…' = ARPACK shift-invert "
        "with that factor; 'lobpcg-amg' = "
        "LOBPCG with a pyamg preconditioner (no factor: large problems); 'scipy' = ARPACK shift-invert "
        "with SuperLU (always available, slow); 'auto' picks by size.",
    )
    tol: float = Field(1e-8, gt=0, lt=1e-2, description="Relative residual tolerance of the eigenpairs.")
    method: Literal["volumetric", "surface"] = Field(
        "volumetric",
        description="Which eigenfunctions segment the cloud: 'volumetric' = the level-set Laplace–Beltrami "
        "operator on Ω = {φ ≥ 1} (the paper's method); 'surface' = the baseline the paper compares with: "
        "eigenfunctions of the point-cloud Laplacian of robust-laplacian (Sharp & Crane 2020) on the points "
        "themselves, extended to the nodes of Ω so that the same segmentation runs on them "
        "(volseg.surface).  'surface' ignores operator, normal_weight, quadrature and solver.",
    )
    surface_neighbors: int = Field(
        30, ge=6, le=100, description="Neighbours per point of the surface baseline's point-cloud Laplacian."
    )
    conductivity: Literal["none", "crease"] = Field(
        "none",
        description="κ in the stiffness, ∫ κ ⟨(P + ε n nᵀ)∇f, ∇h⟩ w: 'none' = 1 (the paper); 'crease' = low on "
        "the concave creases of the surface (volseg.creases.crease_conductivity of the points, carried to the "
        "Gauss points by inverse-distance weights of the 4 nearest points), so that parts meeting at a crease "
        "couple weakly and the low modes change across it.  Needs a closed shell (κ = 1 otherwise, reported). "
        "An experiment: docs/evaluation.md has what it does on the benchmark.",
    )
    crease_scale: float = Field(
        0.05, gt=0, le=10, description="With conductivity 'crease': κ = 1/(1 + d/crease_scale), d the angular "
        "distance η(1 − n_i·n_j) of the point's sharpest edge."
    )
    crease_floor: float = Field(
        0.02, gt=0, le=1, description="With conductivity 'crease': the smallest κ."
    )

    @property
    def effective_level_measure(self) -> str:
        if self.level_measure is not None:
            return self.level_measure
        return LEVEL_MEASURE_DEFAULT if self.operator == "volseg" else "phi"

    @property
    def effective_normal_weight(self) -> float:
        if self.normal_weight is not None:
            return self.normal_weight
        if self.operator != "volseg":
            return 0.0
        # chosen by benchmarks/bench_normal_weight.py: the smallest ε that keeps through-thickness
        # modes out of the first 15 at two grids, with a margin (0.1 suffices for 'phi', 0.2 for 'log')
        return NORMAL_WEIGHT_DEFAULT[self.effective_level_measure]


Modes = list[Annotated[int, Field(ge=1, le=63)]]

#: Most regions a segmentation may ask for (``regions``, ``max_regions``).
MAX_REGIONS = 64


class SegmentationParams(_Model):
    """VPCMS model solved by split Bregman (paper §4, Algorithms 1 and 2), for any number of regions."""

    regions: Annotated[int, Field(ge=2, le=MAX_REGIONS)] | Literal["auto"] = Field(
        2,
        description="Number of regions: an integer from 2 to 64, or 'auto' (chosen by the energy rule of "
        "split_threshold, at most max_regions).  2 runs Algorithm 1 and 4 Algorithm 2 of the paper (unless "
        "algorithm = 'recursive'); any other number, and 'auto', recursive two-region splits: the region "
        "whose best split lowers the Mumford–Shah energy most is split next, every region is one connected "
        "part of Ω (a split that leaves a region in several pieces makes each piece a region); a given K "
        "is the automatic partition merged down or refined (fixed_k 'from-auto', the default) or the "
        "hierarchy's partition brought to K by merging the adjacent pair whose merge costs least (fixed_k "
        "'hierarchy'; see docs/method.md).",
    )
    modes: Literal["auto"] | Annotated[Modes, Field(min_length=1, max_length=16)] | None = Field(
        "auto",
        description="Eigenfunctions that make F, 1-based, counting only non-constant ones (mode 1 is "
        "the first non-constant eigenfunction), or 'auto' (null means the same): the paper's [1] for "
        "Algorithm 1 and [1, 2] for Algorithm 2; for recursive splits the first max_regions − 1 (with "
        "fixed_k 'hierarchy' and a given K, the first max(K − 1, 2)), at most all that the eigen stage "
        "computed, each weighted by √(λ1/λj) (see mode_weighting).",
    )
    weights: list[Annotated[float, Field(gt=0, le=1000)]] | None = Field(
        None, description="λ_l per region (default all 1); only for Algorithms 1 and 2 (2 or 4 regions)."
    )
    algorithm: Literal["paper", "recursive"] = Field(
        "paper",
        description="'paper': 2 regions by Algorithm 1, 4 by Algorithm 2, every other K (and 'auto') by "
        "recursive two-region splits; 'recursive': recursive splits for every K (with the thickness channel, "
        "which Algorithms 1 and 2 do not use; better on four of the five by-segmentation averages of the "
        "benchmark, docs/evaluation.md).",
    )
    max_regions: int = Field(
        12, ge=2, le=MAX_REGIONS, description="With regions = 'auto': at most this many regions."
    )
    split_threshold: float = Field(
        0.05,
        gt=0,
        lt=1,
        description="With regions = 'auto': keep splitting while the best split lowers the Mumford–Shah "
        "energy (data term + cut area) by at least this fraction of the data term of Ω as one region.",
    )
    min_region_fraction: float = Field(
        0.005,
        ge=0,
        lt=0.5,
        description="Recursive splits: a piece of a split smaller than this fraction of the nodes of Ω "
        "goes back to the other side of the cut (no tiny regions); regions below twice this are not split.",
    )
    data_weight: float = Field(
        1.0,
        gt=0,
        le=1000,
        description="Recursive splits: λ of every region (eq. 15), the weight of the data term against the "
        "cut area (grid units: a node weighs λ‖F − c‖², a grid face 1).  Smaller values make cuts cost more, "
        "so they settle where the shape is narrow.",
    )
    mode_weighting: Literal["eigenvalue", "none"] = Field(
        "eigenvalue",
        description="Recursive splits: scale of each mode in F after normalising it to unit RMS over Ω — "
        "'eigenvalue' = mode j times √(λ1/λj) (F is then the commute-time embedding and the coarse modes "
        "dominate), 'none' = all equal.  Algorithms 1 and 2 always weigh the modes equally (the paper).",
    )
    thickness_weight: float = Field(
        3.0,
        ge=0,
        le=100,
        description="Recursive splits: weight of the thickness channel appended to F — the standardised "
        "logarithm of the thickness at the nodes of Ω (thickness_measure), smoothed on the grid graph, so "
        "that cuts go where the thickness changes and a body of one thickness stays whole.  0 = "
        "eigenfunctions only; when the shell encloses nothing see open_shell.  See docs/method.md §6.",
    )
    thickness_measure: Literal["local", "shape-diameter"] = Field(
        "local",
        description="Recursive splits: how the thickness is measured — 'local' = the diameter of the largest "
        "ball inside Ω and the solid it encloses that contains the node (distance transforms; also where "
        "the shell fills a thin part), 'shape-diameter' = the median chord of the enclosed solid along a "
        "cone of inward rays.",
    )
    thickness_smoothing: int = Field(
        20, ge=0, le=500, description="Rounds of neighbour averaging of the log thickness on Ω's grid graph."
    )
    open_shell: Literal["auto", "skip", "as-filled"] = Field(
        "auto",
        description="When Ω's shell encloses nothing (an open scan, or thin walls the shell fills, as under "
        "noise): 'skip' = no thickness channel and no refinement; 'as-filled' = Ω itself is the filled "
        "shape — the local thickness and the refinement's normals are Ω's: better on noisy thin-walled "
        "shapes, worse on open ones (the shape diameter needs an enclosed solid and is skipped either "
        "way); 'auto' (the default) = 'as-filled' when the points scatter off their surface by more than "
        "open_shell_scatter (noise fills thin walls), else 'skip' (a clean open surface).  See "
        "docs/method.md §6–7.",
    )
    seal_leaks: bool = Field(
        True,
        description="Where Ω encloses less than 2 % of its own nodes (a closed surface whose scan has holes, "
        "or a thin wall): roll balls of 2–12 grid spacings in from outside and take what the smallest that "
        "does not pass the holes cannot reach, when it is large, as the enclosed solid (docs/method.md §6); "
        "false = the solid is only what Ω itself encloses.",
    )
    open_shell_scatter: float = Field(
        0.5,
        ge=0,
        le=1,
        description="open_shell 'auto': the surface scatter (median over the points of √(λ0/λ1) of the "
        "covariance of their 16 nearest neighbours: 0 on a plane, 0.00–0.44 on most clean meshes, about 0.5 for "
        "noise of half a point spacing, 0.75 for points in a ball) above which a shell that encloses "
        "nothing is taken as filled.",
    )
    cleanup: bool = Field(
        True,
        description="Coherent parts: on the k-nearest-neighbour graph of the points, every connected "
        "piece of a label with fewer than cleanup_fraction × (number of points) points is merged into its "
        "largest neighbouring piece (repeated until none is left).  The stats of the result say how many "
        "pieces and points moved.",
    )
    cleanup_fraction: float = Field(
        0.01,
        ge=0,
        lt=0.5,
        description="Size below which a connected piece of a label is merged (fraction of the points).",
    )
    cleanup_scope: Literal["islands", "all"] = Field(
        "islands",
        description="Which small pieces the clean-up merges: 'islands' — only the stray pieces of a label, "
        "never its largest piece, so a small region that is one coherent part (a finger, a table leg) "
        "stays; 'all' — every piece below the size, whole small regions included.",
    )
    cleanup_knn: int = Field(8, ge=2, le=64, description="k of the k-nearest-neighbour graph of the clean-up.")
    min_region_points: int = Field(
        8,
        ge=0,
        le=100_000,
        description="A region with fewer points than this — one that no point is nearest to included — is "
        "merged into the region it touches most (on the points' k-nearest-neighbour graph, or for a region "
        "with no points on Ω's grid graph), in its nodes as in its points, and the regions are numbered "
        "again; before the points are labelled and once more after the clean-up.  A given K above the "
        "automatic count makes no such region.  Such a region is no part a person could see: the default, "
        "8, is a point's neighbourhood (cleanup_knn's default).  1 = merge only regions with no points; "
        "0 = keep every region.",
    )
    refine: bool = Field(
        True,
        description="Boundaries on creases: before the labels go to the points, every boundary between two "
        "regions moves to the minimum cut of the grid graph of Ω within refine_hops grid edges of it, with "
        "capacities that are small across concave creases (normals of the filled shape, Ω with the solid its "
        "closed shell bounds; when it encloses nothing see open_shell).  See docs/method.md §7.",
    )
    refine_hops: int = Field(
        4, ge=1, le=50, description="Width of the band a boundary may move in, in grid edges (spacings)."
    )
    refine_convex_weight: float = Field(
        0.0,
        ge=0,
        le=1,
        description="η of a convex crease in the angular distance η(1 − n_i·n_j) of the refinement (1 for a "
        "concave one): lower makes cuts along convex creases dearer relative to concave ones; 0 (the default) "
        "lets only concave creases draw a cut (the minima rule).",
    )
    part_merge: bool = Field(
        True,
        description="With regions = 'auto' (and so for a given K taken from it, fixed_k 'from-auto'), after "
        "the refinement: merge two adjacent regions when their "
        "boundary is no part boundary — it lies on no concave crease (mean crease capacity above "
        "part_merge_crease), the two are alike in thickness (ratio of their median local thicknesses below "
        "part_merge_thickness_ratio) and it is wide (length ≥ part_merge_width × √(area of the larger "
        "region)): a cut across one body, which the eigenfunctions make and people do not.  Each region "
        "merges at most once.  Needs the refinement's normals and the local thickness, so it is skipped "
        "when the shell encloses nothing and open_shell is 'skip' (or 'auto' decides so).  See docs/method.md §7.",
    )
    part_merge_crease: float = Field(
        0.6, gt=0, le=1,
        description="Part merge: a boundary whose mean crease capacity (1 on a plane, about 0.2 across a "
        "concave right angle) is above this lies on no concave crease.",
    )
    part_merge_thickness_ratio: float = Field(
        1.5, ge=1, le=100,
        description="Part merge: two regions whose median local thicknesses differ by less than this factor "
        "are alike in thickness.",
    )
    part_merge_width: float = Field(
        0.5, ge=0, le=100,
        description="Part merge: a boundary at least this many times the square root of the larger region's "
        "area long is a cut across a body (about 2.5 for a sphere cut in half; a neck is far below).",
    )
    sub_parts: bool = Field(
        True,
        description="With regions = 'auto' (and so for a given K taken from it), after the part merge: split "
        "the hierarchy further (to "
        "sub_part_split_threshold / sub_part_max_regions), and within each region make every deeper "
        "region but the largest a region of its own when a concave crease bounds it (mean crease capacity "
        "of its boundary below sub_part_crease) and it stands out (boundary shorter than sub_part_width × "
        "√(its area)): the small parts — legs, arms, a head — that come after the automatic K stops.  Needs "
        "the refinement's normals, so it is skipped when the shell encloses nothing and open_shell is "
        "'skip' (or 'auto' decides so).  See docs/method.md §7.",
    )
    sub_part_crease: float = Field(
        0.3, gt=0, le=1,
        description="Sub-parts: a deeper region whose boundary with the rest of its region has a mean crease "
        "capacity below this is bounded by a concave crease (about 0.2 across a concave right angle).",
    )
    sub_part_width: float = Field(
        2.0, gt=0, le=100,
        description="Sub-parts: a deeper region whose boundary is shorter than this many times the square "
        "root of its own area stands out from its region (a shallow patch ringed by a crease does not).",
    )
    sub_part_split_threshold: float = Field(
        0.002, gt=0, lt=1,
        description="Sub-parts: the deeper partition is the hierarchy where a split no longer lowers the "
        "energy by this fraction of the data term of Ω as one region (split_threshold of the automatic K).",
    )
    sub_part_max_regions: int = Field(
        40, ge=2, le=256,
        description="Sub-parts: … or where it has this many regions.",
    )
    fixed_k: Literal["from-auto", "hierarchy"] = Field(
        "from-auto",
        description="How recursive splits reach a given number of regions K.  'from-auto': from the "
        "partition regions = 'auto' gives (its refinement, part merge and sub-parts included) — fewer "
        "regions by merging the adjacent pair whose merge raises the energy least, more by making regions "
        "of the deeper partition (sub_part_split_threshold, at least K regions) inside its regions, the "
        "one with the most concave boundary (lowest mean crease capacity) first, measured again after each "
        "one added; K equal to the automatic "
        "count gives the automatic result, and every K is a coarsening or a refinement of it.  Where there "
        "are no creases to rank by (the shell encloses nothing and open_shell is 'skip' or 'auto' decides so) or the deeper "
        "partition has fewer than K regions, more regions come from the hierarchy instead.  "
        "'hierarchy': the greedy hierarchy's own partition at K, brought to K by the same merges.  See "
        "docs/method.md §6.",
    )
    mu: float = Field(
        10.0,
        gt=0,
        le=1e6,
        description="Split-Bregman penalty μ (eqs. 24–34).  It sets the speed, not the answer: the fixed "
        "point minimises Σ gψ + Σ‖∇ψ‖ for any μ.  With F at unit RMS per mode the data term is O(1) per "
        "node and the cut costs about 1 per grid face; a small μ moves ψ faster (step g/6μ) but makes the "
        "energy oscillate, a large μ converges slowly.  10 gave monotone energies and 5–50 iterations on "
        "the test shapes.",
    )
    tol: float = Field(
        3e-4,
        gt=0,
        lt=1,
        description="ε0: stop when the RMS change of ψ per node, ‖ψⁿ⁺¹ − ψⁿ‖₂ / √n (over both level sets "
        "for 4 regions), is at most tol.",
    )
    max_iter: int = Field(300, ge=1, le=20000, description="N0: at most this many iterations.")
    stable_iter: int = Field(
        10,
        ge=1,
        le=1000,
        description="Also stop when no node has changed region for this many consecutive iterations (ψ "
        "need not become stationary: a few nodes keep moving below ½).",
    )
    init: Literal["sign", "kmeans"] = Field(
        "sign",
        description="Initial partition: 'sign' = signs of the chosen modes (2 regions: mode sign; 4 regions: "
        "signs of the first two modes, or of one mode and of its deviation from the mean on each half); "
        "'kmeans' = 2-/4-means of the normalised F (deterministic seed).  A recursive split starts from "
        "the best two-means cut of F along its principal axis in the region.",
    )
    boundary: Literal["neumann", "none"] = Field(
        "neumann",
        description="'neumann': ⟨∇ψ, ∇φ⟩ = 0 on ∂Ω, imposed by extending ψ onto the one-ring outside Ω with "
        "a fixed sparse map (upwind discretisation of the condition at the ring nodes, in place of the "
        "per-iteration least squares of eq. 30); 'none': ψ = 0 on the ring (zero padding, condition "
        "ignored) — for comparison only.",
    )

    @field_validator("regions", mode="wrap")
    @classmethod
    def _regions(cls, v, handler):
        # one error at the field itself (not one per member of the union), and no bool
        if isinstance(v, bool) or (isinstance(v, str) and v != "auto"):
            raise PydanticCustomError("regions", "regions must be an integer from 2 to {hi} or 'auto'", {"hi": MAX_REGIONS})
        try:
            return handler(v)
        except ValidationError:
            raise PydanticCustomError(
                "regions", "regions must be an integer from 2 to {hi} or 'auto'", {"hi": MAX_REGIONS}
            ) from None

    @field_validator("modes", mode="wrap")
    @classmethod
    def _modes(cls, v, handler):
        if v is None or v == "auto":
            return "auto"
        if isinstance(v, bool) or not isinstance(v, (list, tuple)):
            raise PydanticCustomError("modes", "modes must be 'auto' or a list of 1 to 16 mode numbers from 1 to 63")
        try:
            out = handler(v)
        except ValidationError:
            raise PydanticCustomError(
                "modes", "modes must be 'auto' or a list of 1 to 16 mode numbers from 1 to 63"
            ) from None
        if len(set(out)) != len(out):
            raise PydanticCustomError("modes", "modes must be distinct")
        return out

    @model_validator(mode="after")
    def _consistent(self) -> "SegmentationParams":
        if self.weights is not None:
            if not self.uses_paper_algorithm:
                raise ValueError("weights apply to Algorithms 1 and 2 only (regions 2 or 4, algorithm 'paper')")
            if len(self.weights) != self.regions:
                raise ValueError(f"weights needs one value per region ({self.regions})")
        return self

    @property
    def uses_paper_algorithm(self) -> bool:
        """True when the paper's Algorithm 1 (2 regions) or 2 (4 regions) runs."""
        return self.algorithm == "paper" and self.regions in (2, 4)

    @property
    def effective_modes(self) -> list[int] | None:
        """The modes given, or the paper's defaults for Algorithms 1/2; None when they depend on the eigen stage."""
        if self.modes != "auto":
            return list(self.modes)
        if self.uses_paper_algorithm:
            return [1] if self.regions == 2 else [1, 2]
        return None


class Spec(_Model):
    """Everything a job needs besides the cloud."""

    density: DensityParams = DensityParams()
    grid: GridParams = GridParams()
    eigen: EigenParams = EigenParams()
    segmentation: SegmentationParams = SegmentationParams()

    @model_validator(mode="after")
    def _modes_within_k(self) -> "Spec":
        modes = self.segmentation.effective_modes
        top = max(modes) if modes else 1
        if top > self.eigen.k - 1:
            raise ValueError(
                f"segmentation.modes asks for mode {top} but eigen.k = {self.eigen.k} gives modes 1..{self.eigen.k - 1}"
            )
        return self


def stage_key(*parts: str) -> str:
    """SHA-256 over the parts, each a string (a parent key or a canonical JSON)."""
    h = hashlib.sha256()
    for p in parts:
        h.update(p.encode())
        h.update(b"\0")
    return h.hexdigest()


#: Revision of each stage's numerics, part of its cache key: bump it when a change of the
#: code changes a stage's results for the same parameters, so that stores and caches made
#: by an older version are not served as this version's results.
#: eigen 2: Gauss points from the spline of log φ (volseg.fem), not of φ.
#: eigen 3: the zero modes of a shape in pieces in a fixed basis (volseg.eigen.canonical_null_space).
#: segmentation 6: a given K of recursive splits from the automatic partition (fixed_k 'from-auto').
#: segmentation 7: a given K above the automatic count re-measures the candidates after each region it
#: adds (volseg.segment.add_regions_to_k).
#: segmentation 8: open_shell 'auto' (the new default) takes a shell that encloses nothing as filled
#: when the points scatter off their surface (volseg.radii.surface_scatter).
#: segmentation 9: regions of fewer than min_region_points points merged (volseg.segment.merge_small_regions).
#: segmentation 10: every given K of recursive splits reached (volseg.segment.split_regions_to_k).
#: segmentation 11: stats.regions_short (why a given K came out with fewer regions), so that a stored
#: result that fell short says so rather than reading as one that did not; and the split back to K
#: tries the median cut where no region has a two-means cut (volseg.segment.split_regions_to_k).
#: eigen 4: the crease conductivity orients its normals with a leaky shell's sealed solid
#: (volseg.creases.enclosed_solid), where before it saw the shell's few enclosed nodes.
STAGE_REVISIONS = {"grid": "1", "eigen": "4", "segmentation": "11"}


def grid_key(cloud_id: str, density: DensityParams, grid: GridParams) -> str:
    return stage_key("grid", STAGE_REVISIONS["grid"], cloud_id, density.canonical_json(), grid.canonical_json())


def eigen_key(grid_key_: str, eigen: EigenParams) -> str:
    return stage_key("eigen", STAGE_REVISIONS["eigen"], grid_key_, eigen.canonical_json())


def segmentation_key(eigen_key_: str, seg: SegmentationParams) -> str:
    return stage_key("segmentation", STAGE_REVISIONS["segmentation"], eigen_key_, seg.canonical_json())
