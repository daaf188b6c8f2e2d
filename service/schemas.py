"""Request and response bodies of the API (pydantic models → the OpenAPI schema)."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from volseg.params import Spec

HEX64 = r"^[0-9a-f]{64}$"
JOB_ID = r"^[A-Za-z0-9_-]{16,64}$"
EXAMPLE_CLOUD_ID = "3f1d0c5f2b8e4a7d9c6b5a4f3e2d1c0b9a8f7e6d5c4b3a291807f6e5d4c3b2a1"
EXAMPLE_JOB_ID = "Xq3v9G2mN8sLw4Zr7TbY1cKd"


class BoundingBox(BaseModel):
    min: list[float] = Field(min_length=3, max_length=3, examples=[[-2.0, -1.0, -1.0]])
    max: list[float] = Field(min_length=3, max_length=3, examples=[[2.0, 1.0, 1.0]])


class MeshSampling(BaseModel):
    """What a mesh's faces added to its vertices."""

    triangles: int = Field(ge=0, description="Faces read, as triangles (polygons fanned).")
    surface_samples: int = Field(
        ge=0,
        description="Points added on the faces where no vertex is within 1.5 sample spacings, when that is at "
        "least half the surface: the last `surface_samples` of `points`, after the file's vertices (`sampled` "
        "= 1 in `labels.ply`).",
    )
    sample_spacing: float | None = Field(
        None, description="Spacing of the samples: the vertices' median nearest-neighbour distance, but at most "
        "sqrt(area / 2000) and at least sqrt(area / VOLSEG_MAX_SURFACE_SAMPLES)."
    )
    gap_share: float | None = Field(
        None,
        ge=0,
        le=1,
        description="Share of the surface farther than 1.5 spacings from every vertex; points are added only "
        "from 0.5 up (a CAD export: a box 0.98; a scanned or remeshed surface: 0 … 0.4).",
    )
    faces_unread: str | None = Field(
        None, description="Why the faces could not be read (the cloud is then the vertices alone)."
    )
    faces_stored: bool = Field(
        False,
        description="Whether the triangles are stored with the cloud, so that its jobs answer `face-labels` and "
        "write a `face` element into `labels.ply`; false when the faces could not be read, and for a mesh "
        "stored by an earlier volseg, which did not keep faces (upload it again: with its faces it is another cloud).",
    )


class Cloud(BaseModel):
    """An uploaded point cloud."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "id": EXAMPLE_CLOUD_ID,
                    "points": 2000,
                    "bbox": {"min": [-2.0, -1.0, -1.0], "max": [2.0, 1.0, 1.0]},
                    "format": "ply",
                    "filename": "dumbbell.ply",
                    "properties": ["x", "y", "z"],
                    "created_at": "2025-01-01T12:00:00Z",
                    "links": {"self": f"/v1/clouds/{EXAMPLE_CLOUD_ID}"},
                }
            ]
        }
    )

    id: str = Field(
        pattern=HEX64,
        description="SHA-256 of the parsed points (little-endian float64, input order): "
        "the same cloud in another format has the same id; of a mesh read with its faces, of the points "
        "and the triangles (another cloud than its vertices alone).",
    )
    points: int = Field(ge=1, description="Number of points.")
    bbox: BoundingBox = Field(description="Axis-aligned bounding box.")
    format: str = Field(
        description="Format of the file of this client's latest upload of the cloud (the same points from "
        "another file are the same cloud; the file's name, format and properties are the upload's)."
    )
    filename: str | None = Field(None, description="Name of the file of this client's latest upload, if it had one.")
    properties: list[str] = Field(
        default_factory=list,
        description="Per-point properties of this client's latest upload, kept for the labelled PLY of "
        "the jobs submitted on it (PLY vertex properties, LAS dimensions, ...).",
    )
    mesh: MeshSampling | None = Field(
        None,
        description="Of a mesh read with `?mesh=auto` (PLY with faces, OFF, OBJ, STL): its faces and the points "
        "added on them; null for a point cloud or `?mesh=vertices`.",
    )
    created_at: datetime = Field(description="When this client last uploaded the cloud (the cloud lists' order).")
    links: dict[str, str]


class JobSubmit(BaseModel):
    """A job: a cloud already uploaded and the spec to run on it."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "cloud_id": EXAMPLE_CLOUD_ID,
                    "spec": {"grid": {"spacing_factor": 1.5}, "segmentation": {"regions": 2, "modes": [1]}},
                }
            ]
        },
    )

    cloud_id: str = Field(pattern=HEX64, description="Id returned by `POST /v1/clouds`.")
    spec: Spec = Field(default_factory=Spec, description="Parameters of the three stages; every field has a default.")


StageStatus = Literal["pending", "running", "waiting", "succeeded", "failed", "cancelled"]
JobStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]


class Stage(BaseModel):
    status: StageStatus = Field(description="`waiting` = another job is computing the same artifact.")
    cached: bool | None = Field(
        None,
        description="True when the stage's result was reused (from an earlier or a "
        "concurrent job), false when this job computed it, null before it ran.",
    )
    seconds: float | None = Field(None, ge=0, description="Wall-clock seconds the stage took in this job.")
    progress: float = Field(0.0, ge=0, le=1)
    message: str | None = None


class Stages(BaseModel):
    density: Stage
    eigensolve: Stage
    segmentation: Stage


class JobError(BaseModel):
    model_config = ConfigDict(extra="allow")
    code: str = Field(description="e.g. `degenerate_input`, `limit_exceeded`, `time_limit`, `internal_error`.")
    detail: str
    stage: str | None = None
    where: str | None = None


class JobEstimate(BaseModel):
    """What a job was estimated to cost before it was queued (see docs/hardening.md)."""

    model_config = ConfigDict(extra="allow")
    points: int = Field(ge=0)
    distinct_points: int = Field(ge=0)
    grid_shape: list[int] = Field(min_length=3, max_length=3)
    grid_spacing: float
    grid_nodes: int = Field(ge=0, description="Nodes of the whole grid box.")
    nodes_in_omega: int = Field(ge=0, description="Estimated grid nodes in Ω (the eigenproblem's size).")
    memory_mb: float = Field(ge=0, description="Estimated peak memory of a worker process (MB).")
    eigensolve_seconds: float = Field(ge=0, description="Estimated eigensolve time (s).")
    stages_cached: bool = Field(
        False,
        description="The density and eigen stages are in the cache: the job runs its segmentation only, and "
        "the limits (which are the eigensolve's) were not applied; memory and time are what computing them "
        "would cost.",
    )


class Job(BaseModel):
    """A segmentation job and where it is."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "id": EXAMPLE_JOB_ID,
                    "status": "running",
                    "progress": 0.42,
                    "cloud_id": EXAMPLE_CLOUD_ID,
                    "spec": Spec().model_dump(mode="json"),
                    "created_at": "2025-01-01T12:00:00Z",
                    "started_at": "2025-01-01T12:00:01Z",
                    "finished_at": None,
                    "stages": {
                        "density": {"status": "succeeded", "cached": True, "seconds": 0.01, "progress": 1.0},
                        "eigensolve": {
                            "status": "running",
                            "cached": False,
                            "seconds": None,
                            "progress": 0.5,
                            "message": "eigensolve",
                        },
                        "segmentation": {"status": "pending", "cached": None, "seconds": None, "progress": 0.0},
                    },
                    "error": None,
                    "links": {"self": f"/v1/jobs/{EXAMPLE_JOB_ID}", "cloud": f"/v1/clouds/{EXAMPLE_CLOUD_ID}"},
                }
            ]
        }
    )

    id: str = Field(pattern=JOB_ID)
    status: JobStatus
    progress: float = Field(ge=0, le=1, description="Whole job, 0–1; it never goes back.")
    cloud_id: str = Field(pattern=HEX64)
    spec: Spec
    created_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None
    stages: Stages
    error: JobError | None = Field(None, description="Why the job failed.")
    estimate: JobEstimate | None = Field(
        None, description="The estimate `POST /v1/jobs` checked against the limits before queuing the job."
    )
    links: dict[str, str] = Field(description="`self`, `cloud`, and the result URLs once they exist.")


class JobList(BaseModel):
    """A page of the client's jobs, newest first (``GET /v1/jobs``)."""

    jobs: list[Job] = Field(description="The jobs of this page, newest first (by `created_at`).")
    next: str | None = Field(
        None,
        description="URL of the next page (the same filters and `limit`, and a `cursor`); null on the last page.",
        examples=["/v1/jobs?limit=20&cursor=MTczNTczNDQwMC4xMjN8WHEzdjlHMm1OOHNMdzRacjdUYlkxY0tk"],
    )


class CloudList(BaseModel):
    """A page of the client's clouds, the latest upload first (``GET /v1/clouds``)."""

    clouds: list[Cloud] = Field(description="The clouds of this page, the latest upload first.")
    next: str | None = Field(
        None, description="URL of the next page (the same `limit`, and a `cursor`); null on the last page."
    )


class Labels(BaseModel):
    labels: list[int] = Field(description="Region of every input point, in input order; 0 is the largest region.")


class Region(BaseModel):
    label: int = Field(ge=0, description="The region's label (0 = most nodes of Ω).")
    points: int = Field(ge=0, description="Input points with this label.")
    nodes: int = Field(ge=0, description="Grid nodes of Ω in the region.")
    parts: int = Field(ge=0, description="Connected pieces of the label on the points' k-nearest-neighbour graph.")


class RegionsShort(BaseModel):
    requested: int = Field(ge=2, description="The K asked for (spec.segmentation.regions).")
    found: int = Field(ge=1, description="The regions there are.")
    reason: str = Field(description="Why fewer: Algorithm 1 or 2 left phases empty, the clean-up took "
                        "regions, no region could be split further, or the clean-up after three rounds of splitting back "
                        "left a region short of min_region_points again (docs/method.md §7).")


class Segmentation(BaseModel):
    regions: list[Region]
    regions_requested: int | Literal["auto"] | None = Field(
        None, description="spec.segmentation.regions: K, or 'auto'; null for results stored by an older version.")
    regions_short: RegionsShort | None = Field(
        None, description="Set when a given K came out with fewer regions than asked for (the worker logs a "
        "warning too); null when it did not, for 'auto', and for results stored by an older version.")
    modes: list[int] = Field(description="Eigenfunctions used (1-based over the non-constant ones).")
    algorithm: str = Field(description="'paper' (Algorithm 1 or 2) or 'recursive' (recursive splits).")
    iterations: int = Field(ge=0)
    stop_reason: str = Field(description="'tol', 'stable_labels', 'max_iter', 'regions', 'auto' or 'no_split'.")
    parts: int = Field(ge=0, description="Coherent parts on the points after the clean-up.")
    cleanup: dict = Field(description="The coherent-parts clean-up: enabled, merged_pieces, merged_points, "
                          "min_points, knn, … (docs/method.md §7).")
    small_regions: dict | None = Field(
        None, description="Regions of fewer than min_region_points points (none included) merged into the region "
        "they touch most: min_points, merged (regions), merged_points, merged_nodes (docs/method.md §7); null for "
        "results stored by an older version.")
    refine: dict = Field(description="Boundaries on creases: enabled, applied (false with a reason when Ω "
                         "encloses nothing and open_shell is 'skip', or 'auto' decided 'skip'), enclosed (whether Ω's "
                         "shell enclosed a solid; when not, open_shell_used and with 'auto' the scatter it was "
                         "decided by), pairs, moved_nodes, hops (docs/method.md §7).")
    thickness: dict = Field(description="The thickness channel of recursive splits: enabled, applied (false "
                            "with a reason for Algorithms 1 and 2, and when Ω encloses nothing and open_shell is "
                            "'skip' (or 'auto' decided 'skip') or the measure is the shape diameter), weight, "
                            "smoothing, measure, open_shell, enclosed, enclosed_fraction (the nodes Ω encloses, as a "
                            "share of its own) and sealed_radius (when a leaky shell was sealed: the radius of the "
                            "ball, grid spacings, that its holes stop), open_shell_used and scatter (when Ω "
                            "encloses nothing: the value used, and the points' surface scatter that 'auto' "
                            "decided by), median_diameter (model units) (docs/method.md §6).")
    part_merge: dict = Field(description="Regions merged across boundaries that are no part boundary (regions "
                             "'auto', and a given K taken from its partition, fixed_k 'from-auto'): enabled, applied (false with a reason when Ω encloses nothing and "
                             "open_shell is 'skip' or 'auto' decided 'skip'), merged (pairs), pairs (capacity, thickness_ratio, width of "
                             "each) (docs/method.md §7).")
    sub_parts: dict = Field(description="Parts bounded by a concave crease added from deeper in the hierarchy "
                            "(regions 'auto', and a given K taken from its partition): enabled, applied (false with a reason when Ω encloses nothing "
                            "and open_shell is 'skip' or 'auto' decided 'skip'), added (parts), deep_regions, parts (capacity, width, nodes "
                            "of each) (docs/method.md §7).")
    fixed_k: dict | None = Field(
        None, description="How a given K of recursive splits was reached (null for regions 'auto' and "
        "Algorithms 1/2, and for results stored by an older version): mode ('from-auto': from the automatic "
        "partition; 'hierarchy': the hierarchy's partition at K), auto_regions (the automatic count), merged "
        "(its regions merged to reach a lower K), added (regions of the deeper partition made to reach a "
        "higher K), fallback (why the hierarchy's partition was taken instead, or null), final_splits (regions "
        "split back at the end, where the clean-up and the merge of small regions had left fewer than K) "
        "(docs/method.md §6).")
    omega_pieces: dict | None = Field(
        None, description="The connected pieces of Ω: pieces, pieces_as_regions (those of at least "
        "min_region_fraction of its nodes: recursive splits start from them, so no region spans two), "
        "largest_fraction.  More than one piece on a single object means gaps in the sampling wider than the "
        "points' Gaussians reach (docs/method.md §6); null for results stored by an older version.")
    seconds: float = Field(ge=0, description="Time of the segmentation stage.")


class Eigenvalues(BaseModel):
    eigenvalues: list[float] = Field(description="λ0 ≤ λ1 ≤ …; λ0 ≈ 0 is the constant mode (mode 0).")
    tangential_fraction: list[float | None] = Field(
        description="Share of each mode's gradient energy that is tangential to the shape (null for λ0)."
    )
    grid: dict = Field(description="`origin`, `spacing` and `shape` of the grid the eigenfunctions live on.")


class PointValues(BaseModel):
    mode: int = Field(ge=0)
    eigenvalue: float
    values: list[float | None] = Field(description="The eigenfunction at every input point, in input order.")


class Health(BaseModel):
    status: Literal["ok"]


class Ready(BaseModel):
    status: Literal["ready"]
    broker: Literal["embedded", "redis"] = Field(
        description="`embedded` (started by `volseg serve`) or `redis` (VOLSEG_REDIS_URL)."
    )
    workers: list[str] = Field(description="Celery workers that answered the ping.")
