"""What the pose engine reads: ``EngineConfig``, built from ``Settings`` by the composition root (or by a tool that
runs the engine itself). Each field is the ``Settings`` field of the same name, whose default and bounds are the
only ones (``from_settings`` copies them; ``defaults()`` takes the class defaults without reading the
environment), so the engine's behaviour is its config and never a stray ``POSEBANK_*`` variable."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict

from service.config import Settings


class EngineConfig(BaseModel):
    """The settings ``PoseEngine`` reads (service/config.py says what each does and what chooses it)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    # runtime
    render_backend: Literal["egl", "osmesa"]
    ort_intra_threads: int
    embed_batch_size: int
    build_nice: int
    crop_margin: float
    # matching
    match_threshold: float
    shortlist: int
    exact_per_object: int
    exact_objects: int
    exact_probe: int
    routed_exact_probe: int
    routed_screen_probe: int
    routed_screen_objects: int
    coarse_int8: bool
    route_objects: int
    route_objects_max: int
    route_share: float
    route_candidates_per_object: int
    bank_read_ahead: Literal["auto", "on", "off"]
    # the pose
    refine_candidates: int
    refine_temperature: float
    refine_radius_deg: float
    render_refine: bool
    render_refine_passes: int
    render_refine_hypotheses: int
    render_refine_size: int
    render_refine_margin: float
    render_refine_pixel_step: int
    render_refine_inlier_px: float
    align_passes: int
    align_max_shift_cells: float
    align_max_scale: float
    align_templates: int
    search_scales: list[float]
    search_below_confidence: float
    search_shifts: list[float]
    search_keeps: Literal["score", "inliers", "confidence"]
    search_align_passes: int | None
    pose_from: Literal["box", "translation", "pnp"]
    correspondence_min_cosine: float
    correspondence_inlier_cells: float
    correspondence_templates: int
    correspondence_depth_correction: bool
    correspondence_max_turn_deg: float
    correspondence_prior_deg: float
    correspondence_ransac: Literal["opencv", "guided"]
    correspondence_without_k: bool
    correspondence_rematch: int
    correspondence_rematch_templates: int
    # detection
    detect_object_sides: list[float]
    detect_max_side: int
    detect_proposals_per_object: int
    detect_objects_verified: int

    @classmethod
    def from_settings(cls, settings: Settings) -> EngineConfig:
        """The engine's fields of ``settings`` (validated there, with their bounds)."""
        return cls(**{name: getattr(settings, name) for name in cls.model_fields})

    @classmethod
    def defaults(cls) -> EngineConfig:
        """The settings' defaults, without reading the environment."""
        return cls.from_settings(Settings.model_construct())

    def with_changes(self, **changes) -> EngineConfig:
        """A copy with ``changes``, held to the settings' bounds (an engine setting tried by a tool or a test)."""
        return type(self).from_settings(Settings.model_validate({**self.model_dump(), **changes}))
