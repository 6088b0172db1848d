"""Request and response models of the API (pydantic); the OpenAPI spec at ``/openapi.json`` comes from them.

Every client-sent value is bounded here: ids are positive 32-bit integers (the catalogue's key type),
names follow the run-name pattern, free text has no control characters and a maximum length, numbers
are finite. Anything else is answered 422 by FastAPI before a handler runs.
"""

from __future__ import annotations

import re
from typing import Annotated, Any, Literal

from pydantic import BaseModel, Field

from miner_core.acquire.sources import PROMPT_SOURCES
from miner_core.pipeline.run_names import RUN_NAME_PATTERN

MAX_ID = 2**31 - 1
MAX_PAGE = 200
# printable text: no control characters (PostgreSQL refuses NUL; none belongs in a filter)
TEXT_PATTERN = r"^[^\x00-\x1f\x7f]*$"
# one to eight registered prompt sources, each with an optional positive quota (miner_core.acquire.mix)
_NAMES = PROMPT_SOURCES.names()
assert all(re.fullmatch(r"[a-z0-9-]+", n) for n in _NAMES)  # plain names: no escape the schema's readers differ on
_SOURCE = "(" + "|".join(_NAMES) + ")(:[1-9][0-9]{0,5})?"
SOURCE_MIX_PATTERN = rf"^{_SOURCE}(,{_SOURCE}){{0,7}}$"

ShapeId = Annotated[int, Field(ge=1, le=MAX_ID)]


class Problem(BaseModel):
    """An error: ``{"detail": ...}`` (a message, or FastAPI's list of validation errors)."""

    detail: Any


# the same, for routes whose success is not JSON (FastAPI would document their errors under that type)
PROBLEM_JSON: dict[int | str, dict[str, Any]] = {
    code: {"content": {"application/json": {"schema": {"type": "object", "properties": {"detail": {}},
                                                       "required": ["detail"]}}}, "description": text}
    for code, text in ((400, "Malformed request"), (404, "No such object"), (422, "Invalid parameters"))
}  # fmt: skip


class ShapeItem(BaseModel):
    """One shape of a listing."""

    id: int
    run: str
    prompt: str | None
    cluster: int = Field(description="The cluster's label within its run.")
    images: int = Field(description="Images in the shape's cluster.")
    reprojection_loss: float = Field(description="Converged silhouette BCE (the paper's acceptance score).")
    one_minus_iou: float
    accepted: bool = Field(description="Automatic acceptance: reprojection_loss <= SHAPEMINER_ACCEPT_MAX_LOSS.")
    field_backend: str
    formats: list[str] = Field(description="Mesh formats in the store (others are converted on download).")
    created_at: str = Field(description="When the shape was filed (ISO 8601, UTC).")
    url: str
    thumbnail_url: str


class ShapeList(BaseModel):
    """A page of shapes: ``total`` matches in all; pass ``next_cursor`` as ``cursor`` for the next page."""

    items: list[ShapeItem]
    total: int
    limit: int
    offset: int
    next_cursor: str | None


class ClusterRef(BaseModel):
    id: int
    label: int
    threshold: float
    size: int
    url: str


class ImagePose(BaseModel):
    """One image of the shape's cluster with its estimated camera (OpenCV, world-to-camera, the image's
    pixel frame: ``x_cam = R @ x_world + t``, pixel ``K @ x_cam / z``) and its reprojection errors."""

    image_id: int
    file: str | None = Field(description="The image's file name or URL (never a server path).")
    width: int | None
    height: int | None
    R: list[list[float]]
    t: list[float]
    K: list[list[float]]
    reprojection_loss: float | None
    one_minus_iou: float | None
    image_url: str | None
    overlay_url: str | None = Field(description="The image with the reprojected silhouette drawn over it (PNG).")
    caption: str | None = Field(None, description="The caption or title its source gave (prompt runs).")
    licence: str | None = Field(None, description="The image's licence as its source states it (prompt runs).")
    attribution: str | None = Field(None, description="Who to credit, as plain text (prompt runs).")


class LeftOutImage(BaseModel):
    """An image of the shape's cluster that the reconstruction left out, and why (too few co-part keypoints,
    too few reconstructed point tracks)."""

    image_id: int
    file: str | None = Field(description="The image's file name or URL (never a server path).")
    reason: str
    image_url: str | None


class ReviewOut(BaseModel):
    id: int
    shape_id: int
    decision: Literal["accept", "reject"]
    note: str
    created_at: str


class ShapeDetail(BaseModel):
    """Everything about one shape."""

    id: int
    run: str
    prompt: str | None
    cluster: ClusterRef
    reprojection_loss: float
    one_minus_iou: float
    accepted: bool
    views_disagreeing: float | None = Field(
        description="Share of the views that the visual hull of the others cannot explain (null: not measured)."
    )
    mirror_asymmetry: float | None = Field(
        description="Asymmetry about the best vertical mirror plane, over the bounding-box diagonal "
        "(null: not measured)."
    )
    rejected_reason: str | None = Field(description="Why the shape is not accepted (null when accepted).")
    field_backend: str
    formats: list[str]
    mesh_keys: dict[str, str] = Field(description="Store keys by format (content-addressed).")
    mesh_urls: dict[str, str]
    thumbnail_urls: list[str] = Field(description="Turntable frames (PNG), evenly spaced azimuths.")
    timings: dict[str, Any]
    metrics: dict[str, Any] | None
    created_at: str | None
    images: list[ImagePose]
    review: ReviewOut | None = Field(description="The newest review, if any.")
    reviews: list[ReviewOut]
    left_out: list[LeftOutImage] = Field(
        default_factory=list, description="Images of the cluster the reconstruction left out, with why (no pose)."
    )


class ClusterImage(BaseModel):
    id: int
    file: str | None
    status: str
    image_url: str | None
    caption: str | None = None
    licence: str | None = None
    attribution: str | None = Field(None, description="Who to credit, as plain text.")


class ClusterDetail(BaseModel):
    id: int
    run: str
    prompt: str | None
    label: int
    threshold: float
    size: int
    shape_id: int | None
    shape_url: str | None
    images: list[ClusterImage]


class StageProgress(BaseModel):
    """One stage of a run (``runs.stages``): items done of total, its seconds when it ended."""

    stage: str = Field(description="acquire | masks | group | reconstruct | file")
    done: int | None
    total: int | None = Field(description="Items to do, when known.")
    unit: str | None = Field(description="images or clusters.")
    started_at: str | None
    ended_at: str | None = Field(description="None while the stage runs.")
    seconds: float | None
    rate: float | None = Field(description="Items done per second of the stage, once it ended.")
    note: str | None = Field(
        None, description="Why the stage left nothing for the next one (group: no cluster to reconstruct)."
    )


class RunHeader(BaseModel):
    """The fields every view of a run starts with (``queries.run_header``)."""

    name: str
    source_kind: str
    prompt: str | None
    status: str = Field(description="queued | running | succeeded | failed | crashed")
    started_at: str | None = Field(description="When the run's flow started (UTC).")
    ended_at: str | None
    duration_s: float | None = Field(description="Start to end; to now while queued or running.")
    stage: str | None = Field(description="The stage in progress, or the last one.")
    stages: list[StageProgress] = Field(description="Each stage's progress and seconds, in pipeline order.")
    heartbeat_at: str | None = Field(
        description="The flow's last heartbeat; a running run silent for longer than SHAPEMINER_HEARTBEAT_TIMEOUT_S "
        "is marked crashed."
    )
    attempts: int = Field(description="How many times the run started (a rerun resumes it).")
    flow_run_id: str | None = Field(description="The Prefect flow run that runs it.")
    flow_run_url: str | None = Field(None, description="The flow run in the Prefect UI, when one is configured.")


class RunSummary(RunHeader):
    images: int
    clusters: int
    shapes: int
    accepted: int
    failed_clusters: int = Field(description="Clusters whose reconstruction failed (reasons in /api/runs/{name}).")
    fallbacks: int = Field(description="How many fallbacks the run recorded (details in /api/runs/{name}).")
    failure: str | None = Field(None, description="Why a failed run failed (its stage and reason).")
    url: str


class RunList(BaseModel):
    """A page of runs, newest first: ``total`` runs in all, ``offset`` skipped, at most ``limit`` returned."""

    items: list[RunSummary]
    total: int
    limit: int
    offset: int


class SkippedImage(BaseModel):
    file: str | None
    status: str
    reason: str | None = Field(
        description="Why the image was not used; a category (e.g. 'network error', 'blocked by the download "
        "guard') where the recorded detail would reveal the miner's network."
    )


class RunTimings(BaseModel):
    wall_s: float | None = Field(description="From the run's start to its end, seconds.")
    reconstruction_s: dict[str, float] = Field(description="Per-stage reconstruction seconds, summed over shapes.")


class ClusterTiming(BaseModel):
    cluster: int | str
    seconds: float | None
    device: str | None
    error: str | None


class RunDetail(RunHeader):
    """One run; its images not used come one page at a time (``skipped_limit`` / ``skipped_offset``)."""

    counts: dict[str, int]
    recorded_counts: dict[str, Any]
    timings: RunTimings
    fallbacks: list[Any]
    skip_reasons: dict[str, int] = Field(
        description="Images not used per reason (the reasons of SkippedImage; the 50 most frequent, the rest "
        "under 'other reasons')."
    )
    skipped: list[SkippedImage] = Field(description="One page of the images not used, in catalogue order.")
    skipped_total: int = Field(description="Images not used in all.")
    skipped_limit: int
    skipped_offset: int
    failed_clusters: dict[str, Any]
    cluster_timings: list[ClusterTiming] = Field(
        default_factory=list, description="Per cluster: reconstruction seconds, device, and why it failed."
    )
    failure_kinds: dict[str, int] = Field(
        default_factory=dict, description="Failed clusters per kind of reason (numbers in the reasons as N)."
    )
    acquisition: dict[str, dict[str, Any]] = Field(
        default_factory=dict,
        description="A prompt run's yield per source: quota asked, images named, the downloader's statuses, error.",
    )
    failure: dict[str, Any] | None = Field(None, description="A failed run's stage and reason.")


class HistogramBin(BaseModel):
    lo: float
    hi: float | None = Field(description="Upper edge (exclusive); null for the open last bin.")
    count: int


class PromptStats(BaseModel):
    prompt: str | None = Field(description="The runs' prompt; null for folder and URL-list runs.")
    runs: int
    images: int
    clusters: int
    shapes: int
    accepted: int
    error_histogram: list[HistogramBin]


class Stats(BaseModel):
    prompts: list[PromptStats]


class Health(BaseModel):
    status: Literal["ok"]


class SourceReady(BaseModel):
    status: Literal["ok", "unavailable"]
    detail: str = Field(description="What the source answered to one cheap request, or why it did not.")


class Ready(BaseModel):
    status: Literal["ok", "unavailable"] = Field(description="The database and the store (the sources do not count).")
    database: Literal["ok", "unavailable"]
    store: Literal["ok", "unavailable"]
    sources: dict[str, SourceReady] = Field(
        default_factory=dict,
        description="The configured prompt sources, probed at most every 5 minutes; one that does not answer "
        "leaves the service ready (the catalogue still serves) but prompt runs acquire nothing from it.",
    )


Text = Annotated[str, Field(pattern=TEXT_PATTERN)]


class ReviewIn(BaseModel):
    """A verdict on a shape."""

    model_config = {"extra": "forbid"}

    decision: Literal["accept", "reject"]
    note: Annotated[str, Field(max_length=2000, pattern=TEXT_PATTERN)] = ""


class _RunCommon(BaseModel):
    model_config = {"extra": "forbid"}

    min_size: Annotated[int, Field(ge=2, le=10_000, description="Smallest cluster reconstructed.")] = 5
    iters: Annotated[int, Field(ge=1, le=100_000, description="Bundle-adjustment steps per cluster.")] = 800
    deployment: Annotated[str, Field(pattern=r"^mine-(folder|prompt)/[a-z0-9][a-z0-9-]{0,99}$")] | None = Field(
        None,
        description="Prefect deployment (flow/deployment); by default mine-folder/mine-folder, or for a prompt "
        "mine-prompt/mine-prompt-<prompt> (a scheduled prompt's) and else mine-prompt/mine-prompt (on demand).",
    )


PathText = Annotated[str, Field(min_length=1, max_length=1000, pattern=TEXT_PATTERN)]


class FolderRunIn(_RunCommon):
    """Mine a folder of images on the machine that runs the flow (masks matched by file stem, optional)."""

    folder: PathText
    masks: PathText | None = None
    name: Annotated[str, Field(pattern=RUN_NAME_PATTERN, description="Run name (a rerun resumes).")]


class PromptRunIn(_RunCommon):
    """Mine the images a text prompt finds."""

    prompt: Annotated[
        str, Field(min_length=1, max_length=200, pattern=r"^[^\x00-\x1f\x7f]*[A-Za-z0-9][^\x00-\x1f\x7f]*$")
    ]
    source: Annotated[str, Field(max_length=300, pattern=SOURCE_MIX_PATTERN)] | None = Field(
        None,
        description="A registered prompt source (wikimedia, openverse, captions, clip-retrieval) or a mix with "
        "quotas, 'wikimedia:200,openverse:100'; default: the service's SHAPEMINER_PROMPT_SOURCE.",
    )
    num_images: Annotated[int, Field(ge=1, le=100_000)] = 200
    name: Annotated[str, Field(pattern=RUN_NAME_PATTERN)] | None = Field(
        None, description="Run name; by default <prompt slug>-<UTC date>, as the nightly schedules name theirs."
    )


RunIn = FolderRunIn | PromptRunIn


class RunStarted(BaseModel):
    name: str
    launcher: str
    status: str
    flow_run_id: str | None
    flow_run_name: str | None
    url: str
