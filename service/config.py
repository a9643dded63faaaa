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
    # Several replicas (docs/scaling.md): a postgresql://... URL puts the objects, the build queue and change
    # notices in PostgreSQL, and ``data_dir`` must then be one folder every replica shares (it holds the meshes
    # and banks), unless ``bank_store_url`` names an S3 bank store. Unset: SQLite in ``data_dir`` and an
    # in-process queue, one box.
    database_url: SecretStr | None = None
    # Connections each replica keeps to the database at most (plus one for change notices); the database's
    # max_connections must cover replicas x (database_pool_size + 1).
    database_pool_size: int = Field(8, ge=1, le=100)
    # With a database_url: a build's lease on its job (renewed while it runs; a replica that dies stops
    # renewing and another claims the job once it expires), the claims a job gets before it is marked failed,
    # and how often a replica re-reads which objects are ready in case it missed a change notice.
    build_lease_s: float = Field(30.0, ge=1.0, le=3600.0)
    build_max_attempts: int = Field(2, ge=1, le=10)
    sync_interval_s: float = Field(30.0, ge=0.5, le=3600.0)
    # Replicas without a shared folder (docs/scaling.md): an s3://bucket/prefix URL keeps every object's mesh,
    # previews and bank in S3-compatible object storage (boto3: the ``s3`` extra), and ``data_dir`` is then each
    # replica's own cache. Needs a database_url. Credentials come from boto3's standard chain
    # (AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY, a profile, an instance or pod role). Unset or empty: the folder.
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
    # ONNX Runtime execution providers, in order of preference (service/inference/providers.py): a comma list or
    # a JSON list, e.g. CUDAExecutionProvider,CPUExecutionProvider; CPU is always added last. One that is not
    # installed is dropped with a start-up warning, or, with ort_providers_required, refuses start-up.
    ort_providers: Annotated[list[str], NoDecode] = ["CPUExecutionProvider"]
    ort_providers_required: bool = False
    # Niceness of the build worker's threads (Linux; its ONNX Runtime, render and crop threads inherit it), so
    # a registration takes the CPU /pose leaves idle instead of sharing it evenly; 0 = same priority as /pose.
    # benchmarks/load_test.py --during-build measures /pose latency while a build runs.
    build_nice: int = Field(10, ge=0, le=19)
    embed_batch_size: int = Field(32, ge=1)

    # --- templates (defaults for registration; each request may override)
    # full-1 (162 views) x 18 in-plane copies = 2916 templates: every rotation lies within 13.6 deg of one
    # (benchmarks/template_coverage.py measures the coverage of a set).
    views: str = "full-1"
    inplane_step_deg: float = Field(20.0, gt=0, le=360)
    render_size: int = Field(320, ge=32, le=2048)
    crop_margin: float = Field(1.1, ge=1.0, le=3.0)

    # --- matching
    match_threshold: float = Field(0.2, ge=-1.0, lt=1.0)
    # Per object: templates kept by the coarse pre-stage (0 = score every template exactly) and
    # templates of those scored exactly (service/engine/matching.py; measured in benchmarks/bench_shortlist.py).
    shortlist: int = Field(128, ge=0)
    exact_per_object: int = Field(32, ge=1)
    exact_objects: int = Field(2, ge=1)
    # With more than ``exact_objects`` objects in a query's cascade, the objects that get every exact candidate
    # scored are those whose best ``exact_probe`` fine candidates score highest exactly. 8 rather than 2: at 1,000
    # objects it keeps the exhaustive best's object for 4 more queries of 100 (benchmarks/bench_many_objects.py
    # --variants; docs/results.md, 2026-12-20); with the 4 synthetic validation objects it changes nothing. It reads 4x
    # the probe rows: at 1,000 objects, whose banks exceed RAM, 2 keeps the first-read p50 under 50 ms.
    exact_probe: int = Field(8, ge=1)
    # The probe's depth for a query the first stage routed (many objects served, see route_objects below): among
    # 64 close objects 8 fine candidates often miss the best template of the query's object, so the probe kept the
    # wrong 2. At 1,000 objects 16 found the exhaustive best for 98.0 % of 200 queries against 96.5 % with 8 (keeping
    # 3 or 4 objects instead: 96.5 %); docs/results.md, 2026-12-21. Fewer objects served keep ``exact_probe``.
    routed_exact_probe: int = Field(16, ge=1)
    # Before that probe, a routed query's screen: every routed object's best ``routed_screen_probe`` fine candidates
    # scored exactly, and only the ``routed_screen_objects`` best objects go on to the probe (0 = no screen). At
    # 1,000 objects it reads 640 templates' rows a query instead of 1,024, with the same 98.0 % of 200 queries
    # finding the exhaustive best (docs/results.md, 2026-12-22).
    routed_screen_probe: int = Field(8, ge=0)
    routed_screen_objects: int = Field(16, ge=1)
    # Coarse stage on 8-bit weights (service/engine/quantised_gemv.py): through ONNX Runtime for every object at
    # once, in a compiled loop for the few objects of a routed (or ``object_ids``-restricted) query; False =
    # float32 numpy.
    coarse_int8: bool = True
    # The first stage across objects (service/engine/routing.py): with more than 2 x ``route_objects`` objects
    # served, only the objects owning the nearest templates (one approximate nearest-neighbour search,
    # ``route_candidates_per_object`` templates per object passed on) get their cascade run: ``route_share`` of
    # the objects served, at least ``route_objects`` and at most ``route_objects_max``. 0 = off, every object's
    # cascade runs. Measured in benchmarks/bench_many_objects.py: at 1,000 close objects 16 found the exhaustive
    # best for 92 % of 100 queries, 64 (6.4 % of them) for 96.5 % of 200, 98.0 % with ``routed_exact_probe`` 16
    # (docs/results.md, 2026-12-21).
    route_objects: int = Field(16, ge=0)
    route_objects_max: int = Field(64, ge=0)
    route_share: float = Field(0.064, ge=0, le=1)
    route_candidates_per_object: int = Field(64, ge=1, le=1_000)
    # Exact-stage rows memory-mapped from the bank files rather than read into memory (service/engine/bank.py):
    # the process then holds only the pre-stages, and the page cache the rows queries read.
    bank_mmap: bool = True
    # Read-ahead advice for the mapped rows (service/engine/mapped.py): before the exact stage scores, every row
    # range it reads is advised to the kernel, so the ones not in the page cache are read together instead of
    # one fault after another (the probe rows of a query routed to 64 objects, none cached: 2.3-2.6 s to 36 ms,
    # benchmarks/bench_cold_rows.py). The advice costs a system call per template, 2-7 ms a query at 1,000 objects
    # when the rows are cached, so "auto" gives it only where the mapped rows outgrow half the memory (the
    # machine's or the container's) and the page cache cannot hold them all.
    bank_read_ahead: Literal["auto", "on", "off"] = "auto"
    # Pose refinement between template poses (geometry.refine_rotation): the score-weighted mean of the best
    # ``refine_candidates`` exact-scored templates of the answer's object within ``refine_radius_deg`` of it
    # (0 = off, the best template's pose as is). Chosen on synthetic validation renders, not on LM-O
    # (benchmarks/tune_refinement.py).
    refine_candidates: int = Field(10, ge=0, le=100)
    refine_temperature: float = Field(0.02, gt=0)
    refine_radius_deg: float = Field(50.0, gt=0, le=180)
    # Render-and-compare refinement of the answer's pose with K (service/engine/refinement.py): passes at most
    # (0 = off; a request's ``refine`` overrides it), the top candidates refined and chosen between, the crop and
    # render side, the crop's margin, the pixel step of the pairs, and the PnP's inlier radius in crop pixels.
    # Off by default: it has not yet beaten the unrefined pose on real images (docs/experiments.md).
    render_refine_passes: int = Field(0, ge=0, le=10)
    render_refine_hypotheses: int = Field(1, ge=1, le=10)
    render_refine_size: int = Field(224, ge=64, le=512)
    render_refine_margin: float = Field(1.2, ge=1.0, le=3.0)
    render_refine_pixel_step: int = Field(2, ge=1, le=8)
    render_refine_inlier_px: float = Field(2.0, gt=0, le=20)
    # Alignment (service/engine/alignment.py): passes that re-crop the query where the best template puts the
    # object and match again (0 = off); the warps searched reach ±align_max_shift_cells grid cells and scales
    # from 1/align_max_scale to align_max_scale. Chosen on synthetic validation renders
    # (model_export/synthetic_eval.py), not on LM-O; one pass costs a second embedding per query.
    align_passes: int = Field(1, ge=0, le=3)
    align_max_shift_cells: float = Field(2.0, ge=0, le=7)
    align_max_scale: float = Field(1.25, ge=1.0, le=2.0)
    align_templates: int = Field(5, ge=1, le=10)  # the best matches aligned; the best-aligned one decides
    # Box search: the query is also cropped from the given box scaled by each further factor about its centre,
    # then moved by each fraction of ``search_shifts`` of its size left, right, up and down; each crop is
    # matched and aligned on its own, which recovers objects a detector's box cuts or misplaces. The first crop
    # is the box as given. Each further crop is only tried while the best answer so far has a confidence below
    # ``search_below_confidence`` (always for a model without a calibration), and the search keeps the answer
    # whose best candidate is the most confident (``search_keeps``; "score": the best template's score, as
    # before 2026-12-22; "inliers": the most correspondence inliers). All chosen on synthetic validation renders,
    # not on LM-O (docs/results.md); each crop costs one or two more embeddings.
    search_scales: list[float] = Field(default_factory=lambda: [1.0, 1.2, 0.85], min_length=1, max_length=5)
    search_below_confidence: float = Field(0.7, ge=0, le=1)
    search_shifts: list[float] = Field(default_factory=lambda: [0.08], max_length=3)
    search_keeps: Literal["score", "inliers", "confidence"] = "confidence"
    # the alignment passes of the search's further crops (None: ``align_passes``, as the first crop's); 0 saves an
    # embedding per further crop at some accuracy on LM-O detector boxes (docs/results.md, 2026-12-22)
    search_align_passes: int | None = Field(None, ge=0, le=3)
    # Where the pose comes from once the templates have matched (service/engine/correspondence.py), with K:
    # "box": the templates' rotation, the translation from the box's size and centre; "translation": the same
    # rotation, the translation solved from the best templates' cell correspondences; "pnp": rotation and
    # translation both from those correspondences (RANSAC PnP started from the templates' pose). Either keeps
    # "box"'s pose where the pairs are too few (or the bank has no cell points). The pairs' inliers are
    # confidence evidence whatever this says, and are read without K too (a virtual crop camera). Pairs below
    # ``correspondence_min_cosine`` are dropped; a pair within ``correspondence_inlier_cells`` grid cells of
    # its reprojection is an inlier; the pairs of the answer's ``correspondence_templates`` best templates (of
    # its object, among the refine_candidates best matches) are solved together. Chosen on synthetic validation
    # renders (model_export/synthetic_eval.py), not on LM-O.
    pose_from: Literal["box", "translation", "pnp"] = "pnp"
    correspondence_min_cosine: float = Field(0.3, ge=-1.0, lt=1.0)
    correspondence_inlier_cells: float = Field(1.0, gt=0, le=7)
    correspondence_templates: int = Field(3, ge=1, le=10)
    # correspondence.spread_depth_correction after the PnP: the depth that gives the inliers' query cell centres'
    # spread (what is left of their sub-cell positions' lean into the object at its outline biases theirs small)
    correspondence_depth_correction: bool = True
    # a PnP rotation further than this from the templates' pose is taken for a wrong solve (the templates' kept)
    correspondence_max_turn_deg: float = Field(30.0, gt=0, le=180)
    # The PnP's rotation is refined as a maximum a posteriori estimate with the templates' rotation as a prior of
    # this spread (correspondence.rotation_prior_refine; 0: off, the plain LM refinement): noisy pairs, or pairs
    # over few pixels, then move it less. Neutral on synthetic validation (5, 10, 20 and off within noise);
    # 5 was chosen on LM-O (bbox 66.9 -> 68.6, detector 61.9 -> 63.0 %), and synthetic_eval's far cameras,
    # added since, rank it first too (docs/results.md).
    correspondence_prior_deg: float = Field(5.0, ge=0, le=180)
    # The PnP's RANSAC: "guided" (kernels.guided_pnp_ransac: Newton steps of three pairs from the templates' pose,
    # up to 400 hypotheses, the best optimised on its inliers) or OpenCV's (iterative solves of five pairs from
    # that pose, 100 rounds). On synthetic validation the two are within 1.2 points in every cell, guided placing more
    # translations within 0.1 d, at 0.7 against 5.0 ms a solve (docs/experiments.md, 2026-12-22).
    correspondence_ransac: Literal["opencv", "guided"] = "guided"
    # Without K, "pnp" solves the rotation in a virtual camera through the crop centre (no translation). On box
    # crops it beats the templates' rotation: synthetic validation (bbox boxes without K) 85.0 -> 90.4 % Acc15,
    # heavily occluded 79.6 -> 81.2 %; LM-O bbox without K 66.6 -> 70.3 %. The paper protocol's ground-truth-pose
    # crops are aligned by construction and keep the templates' rotation (85.1 against 89.0 % with it;
    # model_export.evaluate.engine_settings); docs/results.md.
    correspondence_without_k: bool = True
    # Passes of a second solve: the pairs of the ``correspondence_rematch_templates`` templates nearest the PnP's
    # pose (which show the object most like the query) refined from that pose without RANSAC
    # (correspondence.pnp_refine), kept where as many pairs stay inliers. With "pnp" (without K, with
    # correspondence_without_k). Chosen on synthetic validation: the median rotation error fell in all four
    # protocols, a second pass added nothing; without K, on the crop protocol, 90.4 -> 91.2 % Acc15, heavily
    # occluded 81.2 -> 84.2 % (docs/results.md).
    correspondence_rematch: int = Field(1, ge=0, le=5)
    correspondence_rematch_templates: int = Field(5, ge=1, le=20)
    # Confidence (service/engine/confidence.py): /pose answers "no match" (null answer fields) when the best
    # candidate's calibrated confidence is below this; a request's min_confidence overrides it. Only models whose
    # manifest carries a calibration reject; 0 = always answer. Chosen on synthetic validation renders
    # (model_export/calibrate.py), not on LM-O.
    min_confidence: float = Field(0.5, ge=0, le=1)

    # --- limits
    max_faces: int = Field(1_000_000, ge=1)
    max_image_pixels: int = Field(40_000_000, ge=1)
    max_upload_bytes: int = Field(20 * 1024 * 1024, ge=1)
    max_mesh_bytes: int = Field(200 * 1024 * 1024, ge=1)
    max_mesh_archive_bytes: int = Field(400 * 1024 * 1024, ge=1)  # a .zip mesh's files, decompressed
    # Templates per registered object (views × in-plane copies). The bank holds H·W·D float16 per template
    # (47 KB at 14×14×120, the default model), so the limit is ~0.9 GB; the default set full-1 × 20° is 2,916.
    max_templates_per_object: int = Field(20_000, ge=1)
    job_queue_size: int = Field(8, ge=1)
    max_pending_pose: int = Field(32, ge=1)
    # Threads that decode + estimate /pose requests; ORT already spreads one request over
    # ort_intra_threads cores, so more than a couple only adds contention.
    pose_threads: int = Field(2, ge=1)
    # glibc malloc arenas (0 = leave glibc's default of 8 per core). Each request thread otherwise grows its
    # own arena and the RSS creeps up under repeated load (benchmarks/load_test.py --soak measures it;
    # docs/experiments.md has the numbers that chose 2).
    malloc_arena_max: int = Field(2, ge=0)
    # Threads of numpy's BLAS (OpenBLAS; 0 = its default, one per core). The engine's matrix products are small, and
    # after each one OpenBLAS's other threads spin a while, taking a core from ONNX Runtime's feature stage in a
    # request running beside it: at concurrency 4 the load test answered 48.1-55.9 frames a second with 1 thread
    # against 30.8-34.6 with the default, and p50 26.5 / 28.2 ms at concurrency 1 against 29.4 / 30.2 alternated;
    # a bank build took 21.4 against 20.4 s (docs/results.md, 2026-12-22).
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
