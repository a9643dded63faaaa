"""All settings in one object, read from ``POSEBANK_*`` environment variables (or passed explicitly)."""

from __future__ import annotations

import json
import re
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from service.viewsets import parse_views

REPO_ROOT = Path(__file__).resolve().parent.parent
_BUCKET = re.compile(r"^[a-z0-9][a-z0-9.-]{1,61}[a-z0-9]$")  # an S3 bucket name


def parse_store_url(url: str) -> tuple[str, str]:
    """``s3://bucket[/prefix]`` → (bucket, prefix), the prefix without slashes at its ends ('' for none)."""
    scheme, _, rest = url.partition("://")
    bucket, _, prefix = rest.partition("/")
    if scheme != "s3" or not _BUCKET.match(bucket):
        raise ValueError(f"bank store URL must look like s3://bucket/prefix (a valid S3 bucket name), got {url!r}")
    return bucket, prefix.strip("/")


DEFAULT_MODEL_DIR = REPO_ROOT / "models" / "default"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="POSEBANK_", extra="ignore")

    # --- where things are
    data_dir: Path = Path("./data")
    model: Path = DEFAULT_MODEL_DIR
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=1, le=65535)
    log_level: str = "INFO"
    # Replicas: a postgresql:// URL holds objects, queue and notices; data_dir is then shared (docs/scaling.md).
    database_url: SecretStr | None = None
    # Connections per replica at most (plus one for notices); max_connections must cover replicas × (this + 1).
    database_pool_size: int = Field(8, ge=1, le=100)
    # Replicas: a build's lease on its job (renewed while it runs), the claims before it fails, the ready-set resync.
    build_lease_s: float = Field(30.0, ge=1.0, le=3600.0)
    build_max_attempts: int = Field(2, ge=1, le=10)
    sync_interval_s: float = Field(30.0, ge=0.5, le=3600.0)
    # Replicas without a shared folder: s3://bucket/prefix for meshes, previews and banks (needs database_url).
    bank_store_url: str | None = None
    # The S3 API's address for MinIO, Ceph or another S3-compatible store (http(s)://host:port); unset = AWS.
    s3_endpoint_url: str | None = None

    # --- auth
    admin_token: SecretStr | None = None
    api_key: SecretStr | None = None

    # --- runtime
    render_backend: Literal["egl", "osmesa"] = "egl"
    ort_intra_threads: int = Field(2, ge=1)
    ort_inter_threads: int = Field(1, ge=1)
    # ONNX Runtime providers, preferred first, as a comma or JSON list; CPU always last (inference/providers.py).
    ort_providers: Annotated[list[str], NoDecode] = ["CPUExecutionProvider"]
    # True: a listed provider that is not installed refuses start-up instead of being dropped with a warning.
    ort_providers_required: bool = False
    # Niceness of the build worker's threads (0 = /pose's); benchmarks/load_test.py --during-build measures it.
    build_nice: int = Field(10, ge=0, le=19)
    embed_batch_size: int = Field(32, ge=1)

    # --- templates (defaults for registration; each request may override); benchmarks/template_coverage.py
    views: str = "full-1"
    inplane_step_deg: float = Field(20.0, gt=0, le=360)
    render_size: int = Field(320, ge=32, le=2048)
    crop_margin: float = Field(1.1, ge=1.0, le=3.0)

    # --- matching (service/engine/match/matching.py)
    match_threshold: float = Field(0.2, ge=-1.0, lt=1.0)
    # Per object: templates the coarse stage keeps (0 = all exact) and of those scored exactly; bench_shortlist.py.
    shortlist: int = Field(128, ge=0)
    exact_per_object: int = Field(32, ge=1)
    exact_objects: int = Field(2, ge=1)
    # Fine candidates per object scored exactly to pick the exact_objects objects; bench_many_objects.py --variants.
    exact_probe: int = Field(8, ge=1)
    # The same probe for a query the first stage routed among many objects; benchmarks/bench_many_objects.py.
    routed_exact_probe: int = Field(16, ge=1)
    # A routed query's screen before the probe: candidates per object and objects kept (0 = off); bench_many_objects.py.
    routed_screen_probe: int = Field(8, ge=0)
    routed_screen_objects: int = Field(16, ge=1)
    # The coarse stage on 8-bit weights (engine/quantised_gemv.py; False = float32 numpy); bench_matching.py.
    coarse_int8: bool = True
    # The first stage across objects (engine/routing.py; 0 = off) and how many objects it passes on; bench_many_objects.py.
    route_objects: int = Field(16, ge=0)
    route_objects_max: int = Field(64, ge=0)
    route_share: float = Field(0.064, ge=0, le=1)
    route_candidates_per_object: int = Field(64, ge=1, le=1_000)
    # Exact-stage rows memory-mapped from the bank files rather than read into memory (engine/bank.py).
    bank_mmap: bool = True
    # Read-ahead advice for mapped rows (engine/mapped.py); "auto": when they outgrow half the memory; bench_cold_rows.py.
    bank_read_ahead: Literal["auto", "on", "off"] = "auto"
    # Rotation between the best templates (geometry.refine_rotation; 0 = off); benchmarks/tune_refinement.py.
    refine_candidates: int = Field(10, ge=0, le=100)
    refine_temperature: float = Field(0.02, gt=0)
    refine_radius_deg: float = Field(50.0, gt=0, le=180)
    # Render-and-compare refinement with K (engine/pose/refinement.py; a request's refine overrides the switch) and
    # its passes at most, hypotheses, crop side and margin, pixel step, PnP inlier radius (crop px);
    # posebank eval --protocol bop19 measures it, benchmarks/bench_refinement.py its cost.
    render_refine: bool = False
    render_refine_passes: int = Field(3, ge=1, le=10)
    render_refine_hypotheses: int = Field(1, ge=1, le=10)
    render_refine_size: int = Field(224, ge=64, le=512)
    render_refine_margin: float = Field(1.2, ge=1.0, le=3.0)
    render_refine_pixel_step: int = Field(2, ge=1, le=8)
    render_refine_inlier_px: float = Field(2.0, gt=0, le=20)
    # /detect (engine/detect/detector.py): the object sizes searched (px), the frame side searched at most, the
    # windows verified per object; posebank eval --protocol bop19 --detect measures them.
    detect_object_sides: list[float] = Field(default_factory=lambda: [60.0, 90.0, 135.0, 200.0], min_length=1,
                                             max_length=8)
    detect_max_side: int = Field(640, ge=64, le=4096)
    detect_proposals_per_object: int = Field(6, ge=1, le=50)
    # ... and the objects whose proposals are verified at most (those whose best window scores highest).
    detect_objects_verified: int = Field(16, ge=1, le=1000)
    # Alignment passes (engine/alignment.py; 0 = off) and the warps they search; model_export.synthetic_eval.
    align_passes: int = Field(1, ge=0, le=3)
    align_max_shift_cells: float = Field(2.0, ge=0, le=7)
    align_max_scale: float = Field(1.25, ge=1.0, le=2.0)
    align_templates: int = Field(5, ge=1, le=10)  # the best matches aligned; the best-aligned one decides
    # Box search while unsure: further crops scaled and shifted, the answer search_keeps picks; synthetic_eval.
    search_scales: list[float] = Field(default_factory=lambda: [1.0, 1.2, 0.85], min_length=1, max_length=5)
    search_below_confidence: float = Field(0.7, ge=0, le=1)
    search_shifts: list[float] = Field(default_factory=lambda: [0.08], max_length=3)
    search_keeps: Literal["score", "inliers", "confidence"] = "confidence"
    # Alignment passes of the search's further crops (None: align_passes); posebank eval's detector protocol.
    search_align_passes: int | None = Field(None, ge=0, le=3)
    # The pose from the templates' box, or from their cell pairs: translation only, or PnP; synthetic_eval.
    pose_from: Literal["box", "translation", "pnp"] = "pnp"
    correspondence_min_cosine: float = Field(0.3, ge=-1.0, lt=1.0)
    correspondence_inlier_cells: float = Field(1.0, gt=0, le=7)
    correspondence_templates: int = Field(3, ge=1, le=10)
    # After the PnP, the depth that gives the inliers' cell centres' spread (correspondence.spread_depth_correction).
    correspondence_depth_correction: bool = True
    # A PnP rotation further than this from the templates' pose is taken for a wrong solve (the templates' kept).
    correspondence_max_turn_deg: float = Field(30.0, gt=0, le=180)
    # The templates' rotation as the PnP's prior of this spread (0 = off); posebank eval, synthetic_eval (results.md).
    correspondence_prior_deg: float = Field(5.0, ge=0, le=180)
    # The PnP's RANSAC: guided (kernels.guided_pnp_ransac) or OpenCV's; synthetic_eval (docs/experiments.md).
    correspondence_ransac: Literal["opencv", "guided"] = "guided"
    # Without K, "pnp" solves the rotation in a virtual camera through the crop centre; synthetic_eval.
    correspondence_without_k: bool = True
    # Passes re-solving on the templates nearest the PnP's pose, and how many of them; synthetic_eval.
    correspondence_rematch: int = Field(1, ge=0, le=5)
    correspondence_rematch_templates: int = Field(5, ge=1, le=20)
    # Below this calibrated confidence /pose answers "no match" (0 = always answer); model_export.calibrate.
    min_confidence: float = Field(0.5, ge=0, le=1)
    # /detect lists detections from this calibrated confidence up (0 = all); model_export.calibrate_detection.
    detect_min_confidence: float = Field(0.5, ge=0, le=1)
    # /pose without bbox: "detect" answers from the best of the whole image and /detect's detections (by pose
    # confidence), "whole_image" from the whole image only (a client posting crops, at no detection cost).
    pose_without_bbox: Literal["detect", "whole_image"] = "detect"
    # ... for images whose shorter side is at least this (px); a smaller one is taken as a crop of the object.
    detect_min_frame_side: int = Field(320, ge=1)

    # --- limits
    max_faces: int = Field(1_000_000, ge=1)
    max_image_pixels: int = Field(40_000_000, ge=1)
    max_upload_bytes: int = Field(20 * 1024 * 1024, ge=1)
    max_mesh_bytes: int = Field(200 * 1024 * 1024, ge=1)
    max_mesh_archive_bytes: int = Field(400 * 1024 * 1024, ge=1)  # a .zip mesh's files, decompressed
    # Templates per registered object (views × in-plane copies); the bank grows by H·W·D float16 a template.
    max_templates_per_object: int = Field(20_000, ge=1)
    job_queue_size: int = Field(8, ge=1)
    max_pending_pose: int = Field(32, ge=1)
    # Threads that decode and estimate /pose requests (ONNX Runtime already spreads one over ort_intra_threads).
    pose_threads: int = Field(2, ge=1)
    # glibc malloc arenas (0 = glibc's default); benchmarks/load_test.py --soak measures the memory it holds.
    malloc_arena_max: int = Field(2, ge=0)
    # Threads of numpy's BLAS (0 = one per core); benchmarks/load_test.py measures what they cost /pose.
    blas_threads: int = Field(1, ge=0)

    @field_validator("ort_providers", mode="before")
    @classmethod
    def _providers_list(cls, value: object) -> object:
        if isinstance(value, str):
            text = value.strip()
            names = json.loads(text) if text.startswith("[") else text.split(",")
            return [str(name).strip() for name in names if str(name).strip()]
        return value

    @field_validator("bank_store_url", "s3_endpoint_url", mode="before")
    @classmethod
    def _empty_is_unset(cls, value: object) -> object:
        # A manifest lists an optional setting with an empty value; that means "not set", as unset does.
        return None if isinstance(value, str) and not value.strip() else value

    @field_validator("bank_store_url")
    @classmethod
    def _bank_store_url_parses(cls, value: str | None) -> str | None:
        if value is not None:
            parse_store_url(value)
        return value

    @field_validator("s3_endpoint_url")
    @classmethod
    def _endpoint_is_http(cls, value: str | None) -> str | None:
        if value is not None and not value.startswith(("http://", "https://")):
            raise ValueError(f"s3_endpoint_url must be an http:// or https:// URL, got {value!r}")
        return value

    @model_validator(mode="after")
    def _bank_store_needs_replicas(self) -> Settings:
        # One box keeps everything in data_dir; a remote bank store only makes sense for replicas, which share
        # the objects' metadata through the database.
        if self.bank_store_url is not None and self.database_url is None:
            raise ValueError("POSEBANK_BANK_STORE_URL (an S3 bank store) is for replicas and needs "
                             "POSEBANK_DATABASE_URL (PostgreSQL); one box keeps its banks in POSEBANK_DATA_DIR")
        if self.s3_endpoint_url is not None and self.bank_store_url is None:
            raise ValueError("POSEBANK_S3_ENDPOINT_URL is set but POSEBANK_BANK_STORE_URL is not: set the "
                             "s3://bucket/prefix the banks go to, or unset the endpoint")
        return self

    @model_validator(mode="after")
    def _screen_keeps_what_the_probe_chooses_from(self) -> Settings:
        if self.routed_screen_probe and self.routed_screen_objects < self.exact_objects:
            raise ValueError(f"routed_screen_objects ({self.routed_screen_objects}) must be at least exact_objects "
                             f"({self.exact_objects}): the probe after the screen keeps that many")
        return self

    @field_validator("views")
    @classmethod
    def _views_parse(cls, value: str) -> str:
        parse_views(value)
        return value

    @field_validator("search_shifts")
    @classmethod
    def _search_shifts_small(cls, value: list[float]) -> list[float]:
        if any(not 0.0 < shift <= 0.5 for shift in value):
            raise ValueError(f"search_shifts must lie in (0, 0.5], got {value}")
        return value

    @field_validator("search_scales")
    @classmethod
    def _search_scales_positive(cls, value: list[float]) -> list[float]:
        if any(not 0.25 <= scale <= 4.0 for scale in value):
            raise ValueError(f"search_scales must lie in [0.25, 4], got {value}")
        return value


@lru_cache
def get_settings() -> Settings:
    return Settings()
