"""posebank: object pose from an image crop by matching aggregated features against rendered templates."""

__version__ = "0.1.0"
