"""What the pose engine keeps of a served bank besides its prepared descriptors."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from service.engine.geometry.crop import square_box
from service.engine.match.bank import CompactBank
from service.engine.match.mapped import mapping_of, will_need_segments


@dataclass(frozen=True)
class ServedTemplates:
    """What the engine keeps of a served bank: each template's pose, view, in-plane angle and box, the render
    facts translation needs, and its masked cells' object-frame points. Its descriptors live in the index once
    prepared (only the masked rows); the dense float16 grid they came from is larger, and nothing reads it
    again, so it is not kept.

    Attributes: as ``TemplateBank``'s of the same names; ``cell_points`` and ``row_offsets`` (N + 1,) as the
    compact bank's (template n's points are rows [row_offsets[n], row_offsets[n + 1])), None without points.
    """

    R_m2c: np.ndarray
    view_index: np.ndarray
    inplane_deg: np.ndarray
    boxes: np.ndarray
    meta: dict
    cell_points: np.ndarray | None = None
    row_offsets: np.ndarray | None = None

    _points_mapping: tuple | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:  # frozen: set once, as the dataclass's own __init__ would
        object.__setattr__(self, "_points_mapping", None if self.cell_points is None else mapping_of(self.cell_points))

    @classmethod
    def of(cls, bank: CompactBank) -> ServedTemplates:
        return cls(bank.R_m2c, bank.view_index, bank.inplane_deg, bank.boxes, bank.meta, bank.cell_points,
                   bank.prepared.masked.offsets if bank.cell_points is not None else None)

    def __len__(self) -> int:
        return len(self.R_m2c)

    def square_side(self, template: int) -> float:
        """Side in render pixels of the square template ``template`` was cut from (``inplane_crops``): the
        spec's metric crop at the render distance, or ``square_box`` of its silhouette box and the spec's margin.
        Only banks built with cell points are asked (their meta has the spec)."""
        spec = self.meta["spec"]
        if spec.get("metric_crop_mm") is not None:
            return float(self.meta["focal_px"]) * float(spec["metric_crop_mm"]) / float(self.meta["distance_mm"])
        return float(square_box(self.boxes[template], float(spec["crop_margin"])).side)

    def will_read_points(self, templates: list[int]) -> None:
        """Where the cell points are memory-mapped, have the kernel read those of ``templates`` ahead, together
        (``mapped.will_need_segments``)."""
        points, offsets = self.cell_points, self.row_offsets
        if self._points_mapping is not None and points is not None and offsets is not None and templates:
            will_need_segments(self._points_mapping, offsets, np.asarray(templates), points.shape[1] * points.itemsize)

    def points_of(self, template: int) -> np.ndarray | None:
        """(M, 3) float32 object-frame points of template ``template``'s masked cells (NaN where no depth)."""
        if self.cell_points is None or self.row_offsets is None:
            return None
        return self.cell_points[self.row_offsets[template]:self.row_offsets[template + 1]].astype(np.float32)
