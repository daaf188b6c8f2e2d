"""``volseg eigen`` and ``volseg segment``: the pipeline from the command line.

Both print a line per stage to stderr when it is a terminal (or with ``--progress``)
and always end with a one-line summary on stdout.  Input errors exit with status 2
and a message that names the problem.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from .errors import LimitExceeded, VolsegError
from .params import DensityParams, EigenParams, GridParams, SegmentationParams

log = logging.getLogger(__name__)

_STATE = "state"
_INPUT_HELP = "point cloud: PLY, XYZ/TXT/CSV, OFF, NPY, OBJ, STL, PCD, LAS, LAZ, E57, PTS or PTX"


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Help that shows an option's default where it tells the reader something.

    argparse's :class:`~argparse.ArgumentDefaultsHelpFormatter` appends "(default: …)" to every
    option, which prints "(default: None)" for options whose default is worked out at run time
    (their help says how) and "(default: False)" for every flag.  This one leaves those out, and
    leaves the help alone where it already gives its default in brackets.
    """

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if (action.default is None or action.default is argparse.SUPPRESS or action.nargs == 0
                or "(default" in text):
            return text
        return super()._get_help_string(action)


# ----------------------------------------------------------------------------- options


def _add_mesh_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mesh", choices=("auto", "vertices"), default="auto",
                   help="of a mesh (PLY with faces, OFF, OBJ, STL): 'auto' adds points on its faces where its "
                        "vertices leave the surface unsampled (a CAD export's flat faces), after the vertices "
                        "('sampled' = 1 in the labelled PLY); 'vertices' reads the vertices only")


def _surface_samples_line(cloud) -> str | None:
    """What the faces of a mesh added, for the summary (None when they added nothing)."""
    if cloud.faces_unread:
        return f"faces not read ({cloud.faces_unread}): the cloud is the {cloud.n_points} vertices"
    if not cloud.surface_samples:
        return None
    return (f"{cloud.n_points - cloud.surface_samples} vertices + {cloud.surface_samples} points added on "
            f"{cloud.triangles} faces where the vertices leave gaps (spacing {cloud.sample_spacing:.3g})")


def _add_density_grid_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("density and grid (paper §3.1)")
    d = DensityParams()
    gp = GridParams()
    g.add_argument("--radii", choices=["delaunay", "knn"], default=d.radii,
                   help="radius estimate: Delaunay neighbours without long edges, or k nearest neighbours")
    g.add_argument("--knn", type=int, default=d.knn, help="k of the knn radius estimate")
    g.add_argument("--long-edge-factor", type=float, default=d.long_edge_factor,
                   help="drop Delaunay edges longer than this times the median 6-NN distance")
    g.add_argument("--b0", type=float, default=d.b0, help="blobbyness b0 of the protein model (1/Å²)")
    g.add_argument("--d-atoms", type=float, default=d.d_atoms, help="mean neighbour distance of atoms (Å)")
    g.add_argument("--b", type=float, default=None,
                   help="blobbyness b itself (1/length² in the input's unit); overrides --b0/--d-atoms")
    g.add_argument("--spacing", type=float, default=None, help="grid spacing h (input's length unit)")
    g.add_argument("--resolution", type=int, default=None,
                   help="cells along the longest side of the padded bounding box (instead of --spacing)")
    g.add_argument("--spacing-factor", type=float, default=gp.spacing_factor,
                   help="the spacing when neither --spacing nor --resolution is given = this × mean point radius")


def _add_eigen_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("operator and eigensolver (paper §3.2)")
    e = EigenParams()
    g.add_argument("--k", type=int, default=e.k, help="number of eigenpairs, λ0 = 0 included")
    g.add_argument("--operator", choices=["volseg", "paper"], default=e.operator,
                   help="'volseg' = constants-reproducing basis + normal term; 'paper' = as printed")
    g.add_argument("--normal-weight", type=float, default=None,
                   help="ε of the normal-derivative term (default for volseg 0.3 with --level-measure log, "
                        "0.1 with phi; 0 for paper)")
    g.add_argument("--level-measure", choices=["phi", "log"], default=None,
                   help="weight of the level sets of φ: 'phi' = the paper's ‖∇φ‖, 'log' = ‖∇ log φ‖ (default "
                        "log for volseg, phi for paper; docs/method.md §3)")
    g.add_argument("--quadrature", type=int, default=e.quadrature, help="Gauss points per axis and cell")
    g.add_argument("--solver", default=e.solver,
                   choices=["auto", "lobpcg-pardiso", "arpack-pardiso", "lobpcg-cholmod", "arpack-cholmod",
                            "lobpcg-amg", "scipy"],
                   help="eigensolver (see docs/method.md for which wins at which size)")
    g.add_argument("--tol", type=float, default=e.tol, help="relative residual tolerance")
    g.add_argument("--method", choices=["volumetric", "surface"], default=e.method,
                   help="'volumetric' = level-set Laplace–Beltrami eigenfunctions on Ω (the paper); 'surface' = the "
                        "baseline: eigenfunctions of the point-cloud Laplacian (robust-laplacian) of the points")
    g.add_argument("--surface-neighbors", type=int, default=e.surface_neighbors,
                   help="neighbours per point of the surface baseline's Laplacian")
    add_conductivity_options(g)
    g.add_argument("--max-memory", type=float, default=None, metavar="MB",
                   help="refuse an eigensolve estimated to need more (volseg.costs; default: the memory free "
                        "when the eigensolve would start), rather than let the system's OOM killer end it")


def add_conductivity_options(g) -> None:
    """``--conductivity`` and its two parameters (``volseg eigen/segment`` and ``volseg evaluate``)."""
    e = EigenParams()
    g.add_argument("--conductivity", choices=["none", "crease"], default=e.conductivity,
                   help="κ in the stiffness: 'crease' = low on concave creases, so parts meeting at one couple "
                        "weakly (an experiment, docs/evaluation.md)")
    g.add_argument("--crease-scale", type=float, default=e.crease_scale,
                   help="with --conductivity crease: κ = 1/(1 + d/scale), d the angular distance at the point")
    g.add_argument("--crease-floor", type=float, default=e.crease_floor,
                   help="with --conductivity crease: the smallest κ")


def add_segment_options(p: argparse.ArgumentParser, regions: bool = True,
                        defaults: SegmentationParams | None = None) -> None:
    """The segmentation options (``volseg segment``; ``volseg evaluate`` without ``--regions``, which its protocols set).

    Their defaults are those of ``defaults`` (``SegmentationParams()`` when None).
    """
    g = p.add_argument_group("segmentation (paper §4)")
    s = defaults if defaults is not None else SegmentationParams()
    if regions:
        g.add_argument("--regions", type=_regions_arg, default=s.regions,
                       help="number of regions: an integer ≥ 2 (2 and 4 run the paper's Algorithms 1 and 2, "
                            "others recursive two-region splits) or 'auto'")
    g.add_argument("--modes", default="auto", type=_modes_arg,
                   help="comma-separated modes, 1-based over non-constant eigenfunctions, or 'auto' (1 for two "
                        "regions, 1,2 for four, the first max(K-1, 2) for recursive splits)")
    g.add_argument("--algorithm", choices=["paper", "recursive"], default=s.algorithm,
                   help="'paper': Algorithms 1/2 for 2 and 4 regions; 'recursive': recursive splits for every K")
    g.add_argument("--mode-weighting", choices=["eigenvalue", "none"], default=s.mode_weighting,
                   help="weights of the modes in recursive splits: √(λ_first/λ_j) or none")
    g.add_argument("--max-regions", type=int, default=s.max_regions, help="with --regions auto: at most this many")
    g.add_argument("--split-threshold", type=float, default=s.split_threshold,
                   help="with --regions auto: split while the energy drops by at least this fraction")
    g.add_argument("--cleanup-fraction", type=float, default=s.cleanup_fraction,
                   help="coherent parts: merge connected pieces smaller than this fraction of the points")
    g.add_argument("--no-cleanup", action="store_true", help="keep stray pieces (no coherent-parts clean-up)")
    g.add_argument("--cleanup-scope", choices=["islands", "all"], default=s.cleanup_scope,
                   help="clean-up: merge only the stray pieces of a label ('islands'), or every small piece, "
                        "whole small regions included ('all')")
    g.add_argument("--min-region-points", type=int, default=s.min_region_points,
                   help="merge a region with fewer points than this (one no point is nearest to included) into "
                        "the region it touches most; 1 = only regions without points, 0 = keep every region")
    g.add_argument("--no-refine", action="store_true",
                   help="leave the boundaries where the solver put them (no move onto concave creases)")
    g.add_argument("--refine-hops", type=int, default=s.refine_hops,
                   help="boundaries on creases: how far (grid spacings) a boundary may move")
    g.add_argument("--refine-convex-weight", type=float, default=s.refine_convex_weight,
                   help="boundaries on creases: η of a convex crease in the angular distance (1 = as a concave "
                        "one, 0 = only concave creases draw the cut)")
    g.add_argument("--no-part-merge", action="store_true",
                   help="with --regions auto: keep every region the splits made (no merge across boundaries "
                        "that lie on no concave crease, between regions of one thickness, across a body)")
    g.add_argument("--part-merge-crease", type=float, default=s.part_merge_crease,
                   help="part merge: mean crease capacity above which a boundary lies on no concave crease")
    g.add_argument("--part-merge-thickness-ratio", type=float, default=s.part_merge_thickness_ratio,
                   help="part merge: regions whose median thicknesses differ by less than this factor are alike")
    g.add_argument("--part-merge-width", type=float, default=s.part_merge_width,
                   help="part merge: least boundary length over √(area of the larger region)")
    g.add_argument("--no-sub-parts", action="store_true",
                   help="with --regions auto: add no parts from deeper in the hierarchy (regions bounded by a "
                        "concave crease inside a region)")
    g.add_argument("--sub-part-crease", type=float, default=s.sub_part_crease,
                   help="sub-parts: mean crease capacity of the boundary below which a concave crease bounds it")
    g.add_argument("--sub-part-width", type=float, default=s.sub_part_width,
                   help="sub-parts: most boundary length over √(area of the part)")
    g.add_argument("--fixed-k", choices=["from-auto", "hierarchy"], default=s.fixed_k,
                   help="a given K of recursive splits: from the automatic partition (merged down, or refined "
                        "with the deeper regions of most concave boundary; K = the automatic count gives it) or "
                        "the hierarchy's own partition at K")
    g.add_argument("--thickness-weight", type=float, default=s.thickness_weight,
                   help="recursive splits: weight of the thickness channel appended to the eigenfunctions "
                        "(0 = eigenfunctions only)")
    g.add_argument("--open-shell", choices=["auto", "skip", "as-filled"], default=s.open_shell,
                   help="when the shell encloses nothing: do without the thickness channel and the refinement "
                        "('skip'), take Ω itself as the filled shape for both ('as-filled': better on noisy "
                        "thin walls, worse on open scans), or 'as-filled' when the points scatter off their "
                        "surface by more than --open-shell-scatter, else 'skip' ('auto')")
    g.add_argument("--no-seal-leaks", action="store_true",
                   help="where the shell encloses almost nothing, do not seal it with the smallest ball that "
                        "does not pass its holes (a scan of a closed object with holes): the solid is only what "
                        "Ω itself encloses")
    g.add_argument("--open-shell-scatter", type=float, default=s.open_shell_scatter,
                   help="--open-shell auto: the surface scatter (median √(λ0/λ1) of 16-neighbour covariances; "
                        "0 on a plane, about 0.5 for noise of half a point spacing) above which a shell that "
                        "encloses nothing is taken as filled")
    g.add_argument("--thickness-measure", choices=["local", "shape-diameter"], default=s.thickness_measure,
                   help="recursive splits: the local thickness of the filled shape (the largest inscribed ball "
                        "containing the node) or the shape diameter of the enclosed solid (a cone of inward rays)")
    g.add_argument("--thickness-smoothing", type=int, default=s.thickness_smoothing,
                   help="rounds of neighbour averaging of the log thickness on the grid graph of Ω")
    g.add_argument("--mu", type=float, default=s.mu, help="split-Bregman penalty μ")
    g.add_argument("--seg-tol", type=float, default=s.tol, help="ε0: stop when ‖ψⁿ⁺¹−ψⁿ‖/√n ≤ this")
    g.add_argument("--max-iter", type=int, default=s.max_iter, help="N0: at most this many iterations")
    g.add_argument("--stable-iter", type=int, default=s.stable_iter,
                   help="stop when the labels have not changed for this many iterations")
    g.add_argument("--init", choices=["sign", "kmeans"], default=s.init, help="initial partition")


def _regions_arg(text: str):
    """``--regions``: 'auto' or an integer."""
    if text == "auto":
        return "auto"
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer or 'auto', got {text!r}") from None


def _modes_arg(text: str):
    """``--modes``: 'auto' or comma-separated integers (their range is SegmentationParams' to check)."""
    if not text or text == "auto":
        return "auto"
    try:
        return [int(m) for m in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'auto' or comma-separated mode numbers, got {text!r}") from None


def _density_params(a) -> tuple[DensityParams, GridParams]:
    d = DensityParams(radii=a.radii, knn=a.knn, long_edge_factor=a.long_edge_factor, b0=a.b0,
                      d_atoms=a.d_atoms, b=a.b)
    g = GridParams(spacing=a.spacing, resolution=a.resolution, spacing_factor=a.spacing_factor)
    return d, g


def _eigen_params(a) -> EigenParams:
    return EigenParams(k=a.k, operator=a.operator, normal_weight=a.normal_weight,
                       level_measure=a.level_measure, quadrature=a.quadrature,
                       solver=a.solver, tol=a.tol, method=a.method, surface_neighbors=a.surface_neighbors,
                       conductivity=a.conductivity, crease_scale=a.crease_scale, crease_floor=a.crease_floor)


def segment_params(a, regions: int | str | None = None) -> SegmentationParams:
    """SegmentationParams from the options of :func:`add_segment_options` (``regions`` instead of ``a.regions``)."""
    modes = a.modes if isinstance(a.modes, list) else _modes_arg(a.modes)  # a default given as text
    return SegmentationParams(regions=a.regions if regions is None else regions, modes=modes,
                              algorithm=a.algorithm, mode_weighting=a.mode_weighting, max_regions=a.max_regions,
                              split_threshold=a.split_threshold, cleanup=not a.no_cleanup,
                              refine=not a.no_refine, refine_hops=a.refine_hops,
                              refine_convex_weight=a.refine_convex_weight,
                              part_merge=not a.no_part_merge, part_merge_crease=a.part_merge_crease,
                              part_merge_thickness_ratio=a.part_merge_thickness_ratio,
                              part_merge_width=a.part_merge_width,
                              sub_parts=not a.no_sub_parts, sub_part_crease=a.sub_part_crease,
                              sub_part_width=a.sub_part_width, fixed_k=a.fixed_k,
                              thickness_weight=a.thickness_weight, thickness_smoothing=a.thickness_smoothing,
                              thickness_measure=a.thickness_measure, open_shell=a.open_shell,
                              open_shell_scatter=a.open_shell_scatter, seal_leaks=not a.no_seal_leaks,
                              cleanup_scope=a.cleanup_scope, min_region_points=a.min_region_points,
                              cleanup_fraction=a.cleanup_fraction, mu=a.mu, tol=a.seg_tol, max_iter=a.max_iter,
                              stable_iter=a.stable_iter, init=a.init)


# ----------------------------------------------------------------------------- helpers


class _Reporter:
    """Progress lines on stderr (a terminal, or when asked)."""

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self._last = ""

    def stage(self, name: str):
        def progress(fraction: float, message: str) -> None:
            line = f"[{name}] {100 * fraction:5.1f}%  {message}"
            if self.enabled and line != self._last:
                print(line, file=sys.stderr, flush=True)
                self._last = line

        return progress


def at_least_one(text: str) -> int:
    """argparse type: an integer >= 1 (a count of processes or jobs)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def save_result(directory: Path, result) -> None:
    """Write a stage result as ``*.npy`` files plus ``meta.json``."""
    directory.mkdir(parents=True, exist_ok=True)
    arrays, meta = result.to_arrays()
    for name, arr in arrays.items():
        np.save(directory / f"{name}.npy", np.asarray(arr), allow_pickle=False)
    (directory / "meta.json").write_text(json.dumps(meta, indent=1, default=float))


def load_result(directory: Path, cls):
    """A stage result written by :func:`save_result`; a directory that holds none is a VolsegError."""
    try:
        meta = json.loads((directory / "meta.json").read_text())
        arrays = {p.stem: np.load(p, allow_pickle=False) for p in directory.glob("*.npy")}
        return cls.from_arrays(arrays, meta)
    except (OSError, ValueError, KeyError, TypeError) as exc:  # missing, cut short, or another program's files
        raise VolsegError(f"no readable {directory.name} result in {directory} ({type(exc).__name__}: {exc}); "
                          "give --eigen-dir the output directory of `volseg eigen -o DIR`",
                          code="bad_eigen_dir") from None


def prepare_outputs(*files: str | None, folders: tuple[str, ...] = ()) -> None:
    """Make the folders of the files about to be written (and ``folders``), before anything is computed.

    A path that cannot be written (a file where a folder should be, a folder that is not writable)
    then fails at once with a VolsegError instead of after the stages, with a traceback.
    """
    wanted = [(str(f), Path(f).parent) for f in files if f] + [(str(d), Path(d)) for d in folders if d]
    for path, folder in wanted:
        for ancestor in (folder, *folder.parents):
            if ancestor.exists():
                if not ancestor.is_dir():
                    raise VolsegError(f"cannot write {path}: {ancestor} is a file, not a folder", code="bad_output")
                break
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise VolsegError(f"cannot write {path}: {exc.strerror or exc}", code="bad_output") from None
        if not os.access(folder, os.W_OK):
            raise VolsegError(f"cannot write {path}: {folder} is not writable", code="bad_output")


def write_eigen_outputs(outdir: Path, dens, eig) -> None:
    """eigenvalues.json, point_values.npy, coefficients and the volumes (NPY and NRRD)."""
    from .output import write_volume_nrrd

    outdir.mkdir(parents=True, exist_ok=True)
    g = eig.grid
    doc = {
        "eigenvalues": [float(v) for v in eig.eigenvalues],
        "tangential_fraction": [None if not np.isfinite(v) else float(v) for v in eig.tangential_fraction],
        "grid": {"shape": list(g.shape), "spacing": g.spacing, "origin": list(g.origin)},
        "nodes_in_omega": int(eig.omega_index.shape[0]),
        "unknowns": int(eig.stats.get("unknowns", 0)),
        "points": dens.n_input,
        "b": dens.b,
        "stats": eig.stats,
    }
    (outdir / "eigenvalues.json").write_text(json.dumps(doc, indent=1, default=float))
    np.save(outdir / "point_values.npy", eig.point_values)
    np.save(outdir / "coefficients.npy", eig.bspline_coefficients)
    np.save(outdir / "coefficient_nodes.npy", eig.bspline_index)
    volumes = np.stack([eig.volume(j) for j in range(eig.k)])
    np.save(outdir / "volumes.npy", volumes)
    vol_dir = outdir / "volumes"
    vol_dir.mkdir(exist_ok=True)
    for j in range(eig.k):
        write_volume_nrrd(vol_dir / f"mode_{j:02d}.nrrd", volumes[j], g.origin, g.spacing)
    save_result(outdir / _STATE / "density", dens)
    save_result(outdir / _STATE / "eigen", eig)


def _run_eigen_stages(a, reporter, check_cloud=None):
    """Read the input and compute its density and eigen stages; ``check_cloud(cloud)`` may refuse it first."""
    from .io import read_cloud
    from .pipeline import compute_density, compute_eigen

    t0 = time.perf_counter()
    cloud = read_cloud(a.input, mesh=a.mesh)
    t_read = time.perf_counter() - t0
    if check_cloud is not None:
        check_cloud(cloud)
    dens = compute_density(cloud.points, *_density_params(a), progress=reporter.stage("density"))
    eigen = _eigen_params(a)
    _check_eigensolve_memory(dens, eigen, a.max_memory)
    eig = compute_eigen(dens, eigen, progress=reporter.stage("eigensolve"))
    return cloud, dens, eig, t_read


def _check_eigensolve_memory(dens, eigen: EigenParams, max_memory_mb: float | None) -> None:
    """Refuse an eigensolve on Ω that would not fit (the service's up-front check, for the command line)."""
    if eigen.method != "volumetric":  # the surface baseline's matrices are of the points, not of Ω
        return
    import psutil

    from .costs import eigensolve_memory_mb

    nodes = dens.nodes_in_omega
    need = eigensolve_memory_mb(nodes, eigen.k)
    limit = max_memory_mb if max_memory_mb is not None else psutil.virtual_memory().available / 2**20
    if need > limit:
        where = "the --max-memory of" if max_memory_mb is not None else "the memory free on this machine,"
        raise LimitExceeded(
            f"the eigensolve of {nodes:,} grid nodes in Ω would need about {need:,.0f} MB, more than {where} "
            f"{limit:,.0f} MB — use a coarser grid (a larger --spacing-factor, or --spacing / --resolution)",
            where="grid")


def _one_line(exc: ValidationError) -> str:
    """Pydantic's errors as one line, each named by its command-line option (``spacing_factor`` →
    ``--spacing-factor``)."""
    return "; ".join(f"--{str(e['loc'][-1]).replace('_', '-')}: {e['msg']}" if e["loc"] else e["msg"]
                     for e in exc.errors())


def _eigen_summary(dens, eig, t_read) -> str:
    s = dens.stats
    e = eig.stats
    return (
        f"{s['points']} points, {e['nodes_in_omega']} nodes in Ω, {e['unknowns']} unknowns, "
        f"{e['nonzeros']} non-zeros; seconds: read {t_read:.2f}, radii {s['seconds_radii']:.2f}, "
        f"density {s['seconds_density']:.2f}, assembly {e['seconds_assembly']:.2f}, "
        f"eigensolve {e['seconds_eigensolve']:.2f} ({e['solver']})"
    )


# ----------------------------------------------------------------------------- commands


def cmd_eigen(a) -> int:
    reporter = _Reporter(a.progress or sys.stderr.isatty())
    try:
        prepare_outputs(folders=(a.output,))
        cloud, dens, eig, t_read = _run_eigen_stages(a, reporter)
        try:
            write_eigen_outputs(Path(a.output), dens, eig)
        except OSError as exc:  # the disk filled up, a name in the way
            raise VolsegError(f"cannot write {a.output}: {exc}", code="bad_output") from None
    except VolsegError as exc:
        print(f"volseg eigen: error: {exc.message}" + (f" ({exc.where})" if exc.where else ""), file=sys.stderr)
        return 2
    except ValidationError as exc:
        print(f"volseg eigen: error: invalid parameters: {_one_line(exc)}", file=sys.stderr)
        return 2
    if (line := _surface_samples_line(cloud)) is not None:
        print(line)
    print(_eigen_summary(dens, eig, t_read))
    return 0


def _label_format(option: str, path: str | None) -> str | None:
    """The format of a labels file, from its suffix (None without the option)."""
    from .output import LABEL_FORMATS

    if not path:
        return None
    fmt = Path(path).suffix.lstrip(".").lower()
    if fmt not in LABEL_FORMATS:
        # the suffix picks the format: a labels.txt used to receive NPY bytes without a word
        raise VolsegError(f"{option} {path}: the suffix picks the format, one of .npy, .json or .csv",
                          code="bad_output")
    return fmt


def cmd_segment(a) -> int:
    from .io import read_cloud
    from .segment.stage import SMALL_ENCLOSURE
    from .output import face_labels, write_labelled_ply, write_labels
    from .pipeline import DensityResult, EigenResult, compute_segmentation

    reporter = _Reporter(a.progress or sys.stderr.isatty())
    try:
        seg_params = segment_params(a)
        label_format, face_format = _label_format("--labels", a.labels), _label_format("--face-labels", a.face_labels)
        prepare_outputs(a.output, a.labels, a.face_labels,
                        folders=(a.eigen_out,) if a.eigen_out and not a.eigen_dir else ())

        def check_cloud(cloud):
            if a.face_labels and cloud.faces is None:
                why = f"its faces could not be read: {cloud.faces_unread}" if cloud.faces_unread else (
                    "it was read with --mesh vertices" if a.mesh == "vertices" else "it is a point cloud")
                raise VolsegError(f"--face-labels {a.face_labels}: {a.input} has no faces ({why})", code="bad_output")

        if a.eigen_dir:
            state = Path(a.eigen_dir) / _STATE
            t0 = time.perf_counter()
            cloud = read_cloud(a.input, mesh=a.mesh)
            t_read = time.perf_counter() - t0
            check_cloud(cloud)
            dens = load_result(state / "density", DensityResult)
            eig = load_result(state / "eigen", EigenResult)
            if dens.n_input != cloud.points.shape[0]:
                raise VolsegError(f"{a.eigen_dir} was computed for {dens.n_input} points, the input has "
                                  f"{cloud.points.shape[0]}", code="mismatch")
        else:
            cloud, dens, eig, t_read = _run_eigen_stages(a, reporter, check_cloud)
        explicit = seg_params.effective_modes
        if explicit and max(explicit) >= eig.k:
            raise VolsegError(f"modes {explicit} need k > {max(explicit)} "
                              f"eigenpairs; there are {eig.k}", code="invalid_spec")
        seg = compute_segmentation(dens, eig, seg_params, progress=reporter.stage("segmentation"))
        try:
            write_labelled_ply(a.output, cloud.points, seg.labels, cloud.properties, binary=not a.ascii,
                               faces=cloud.faces)
            if a.labels:
                write_labels(a.labels, seg.labels, label_format)
            if a.face_labels:
                write_labels(a.face_labels, face_labels(cloud.faces, seg.labels), face_format)
            if a.eigen_out and not a.eigen_dir:
                write_eigen_outputs(Path(a.eigen_out), dens, eig)
        except OSError as exc:  # the disk filled up, a name in the way
            raise VolsegError(f"cannot write the outputs: {exc}", code="bad_output") from None
    except VolsegError as exc:
        print(f"volseg segment: error: {exc.message}" + (f" ({exc.where})" if exc.where else ""), file=sys.stderr)
        return 2
    except ValidationError as exc:
        print(f"volseg segment: error: invalid parameters: {_one_line(exc)}", file=sys.stderr)
        return 2
    sizes = ", ".join(f"{r['points']}" for r in seg.regions)
    es = eig.stats
    cl = seg.stats.get("cleanup", {})
    if cl.get("enabled"):
        coherent = (f"{seg.stats.get('parts')} coherent parts (clean-up merged {cl.get('merged_pieces', 0)} pieces, "
                    f"{cl.get('merged_points', 0)} points, below {cl.get('min_points', 0)} points)")
    else:
        coherent = f"{seg.stats.get('parts')} connected parts (no clean-up)"
    rf = seg.stats.get("refine", {})
    if rf.get("applied"):
        n_b = rf.get("pairs", 0)
        coherent += f"; {rf.get('moved_nodes', 0)} nodes moved onto creases across {n_b} boundar{'y' if n_b == 1 else 'ies'}"
    elif rf.get("enabled"):
        coherent += f"; boundaries not refined: {rf.get('reason', 'one region')}"
    pm = seg.stats.get("part_merge", {})
    if pm.get("applied") and pm.get("merged"):
        n_m = pm["merged"]
        coherent += f"; {n_m} pair{'' if n_m == 1 else 's'} of regions merged across plain boundaries"
    sp = seg.stats.get("sub_parts", {})
    if sp.get("applied") and sp.get("added"):
        n_a = sp["added"]
        coherent += f"; {n_a} part{'' if n_a == 1 else 's'} bounded by concave creases added"
    sr = seg.stats.get("small_regions") or {}
    if sr.get("merged"):
        n_s = sr["merged"]
        coherent += (f"; {n_s} region{'' if n_s == 1 else 's'} of fewer than {sr['min_points']} points merged "
                     f"into {'its neighbour' if n_s == 1 else 'their neighbours'}")
    fk = seg.stats.get("fixed_k") or {}
    if fk.get("mode") == "from-auto" and fk.get("fallback") is None:
        coherent += f"; K from the automatic partition of {fk['auto_regions']} region{'' if fk['auto_regions'] == 1 else 's'}"
        if fk.get("merged"):
            coherent += f" ({fk['merged']} merged)"
        elif fk.get("added"):
            coherent += f" ({fk['added']} deeper added)"
    elif fk.get("fallback"):
        coherent += f"; K from the hierarchy ({fk['fallback']})"
    if fk.get("final_splits"):
        n_f = fk["final_splits"]
        coherent += f"; {n_f} region{'' if n_f == 1 else 's'} split back to reach K"
    short = seg.stats.get("regions_short")
    if short:
        coherent += f"; {short['found']} of the {short['requested']} regions asked for: {short['reason']}"
    op = seg.stats.get("omega_pieces") or {}
    if op.get("pieces_as_regions", 1) > 1:
        coherent += f"; Ω in {op['pieces_as_regions']} separate pieces (gaps in the sampling?)"
    th = seg.stats.get("thickness", {})
    features = f"modes {seg.modes}"
    if th.get("applied"):
        filled = ""
        if th.get("open_shell_used") == "as-filled":  # an open shell measured as the filled shape
            filled = ", the open shell taken as filled" + (f": scatter {th['scatter']:.2f}" if "scatter" in th else "")
        features += (f" + thickness ({th['measure']}, weight {th['weight']:g}, "
                     f"median {th['median_diameter']:.3g}{filled})")
        if th.get("sealed_radius"):  # a leaky shell sealed (volseg.creases.sealed_solid)
            features += (f" (Ω's shell leaks: a ball of {th['sealed_radius']} grid spacings does not pass its holes "
                         f"and finds {100 * th['enclosed_fraction']:.3g} % of Ω inside)")
        elif th.get("enclosed") and th.get("enclosed_fraction", 1.0) < SMALL_ENCLOSURE:
            features += (f" (Ω encloses only {100 * th['enclosed_fraction']:.2g} % of itself: if most points "
                         "are in one region, try --thickness-weight 0)")
    elif th.get("enabled") and th.get("reason"):
        features += f" (no thickness: {th['reason']})"
    if (line := _surface_samples_line(cloud)) is not None:
        print(line)
    print(
        f"{len(seg.regions)} regions ({sizes} points) in {coherent} from {features}; {seg.iterations} iterations "
        f"({seg.stop_reason}); seconds: read {t_read:.2f}, density {dens.stats.get('seconds_radii', 0) + dens.stats.get('seconds_density', 0):.2f}, "
        f"eigensolve {es.get('seconds_assembly', 0) + es.get('seconds_eigensolve', 0):.2f}"
        f"{' (reused)' if a.eigen_dir else ''}, segmentation {seg.stats.get('seconds', 0):.2f}"
    )
    return 0


def register(sub) -> None:
    fmt = HelpFormatter
    p = sub.add_parser("eigen", help="volumetric Laplace–Beltrami eigenpairs of a point cloud", formatter_class=fmt,
                       description="Compute the k smallest eigenpairs of the level-set Laplace–Beltrami operator "
                                   "on Ω = {φ ≥ 1} and write them to OUTDIR.")
    p.add_argument("input", help=_INPUT_HELP)
    _add_mesh_option(p)
    p.add_argument("-o", "--output", required=True, metavar="OUTDIR", help="output directory")
    p.add_argument("--progress", action="store_true", help="progress lines even when stderr is not a terminal")
    _add_density_grid_options(p)
    _add_eigen_options(p)
    p.set_defaults(func=cmd_eigen)

    p = sub.add_parser("segment", help="segment a point cloud into parts (writes a labelled PLY)", formatter_class=fmt,
                       description="Run density, eigensolve and VPCMS segmentation and write a labelled PLY.")
    p.add_argument("input", help=_INPUT_HELP)
    _add_mesh_option(p)
    p.add_argument("-o", "--output", required=True, metavar="OUTPUT.ply",
                   help="labelled PLY to write (of a mesh read with its faces, the labelled mesh)")
    p.add_argument("--labels", default=None, metavar="OUT.npy",
                   help="also write the labels; the suffix picks the format: .npy, .json or .csv")
    p.add_argument("--face-labels", default=None, metavar="OUT.csv",
                   help="also write a mesh's face labels (the label most of a triangle's corners have, in the "
                        "file's face order); the suffix picks the format: .npy, .json or .csv")
    p.add_argument("--eigen-dir", default=None, help="reuse the output directory of an earlier `volseg eigen`")
    p.add_argument("--eigen-out", default=None, help="also write the eigen outputs to this directory")
    p.add_argument("--ascii", action="store_true", help="ASCII PLY instead of binary little-endian")
    p.add_argument("--progress", action="store_true", help="progress lines even when stderr is not a terminal")
    _add_density_grid_options(p)
    _add_eigen_options(p)
    add_segment_options(p)
    p.set_defaults(func=cmd_segment)
