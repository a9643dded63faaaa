"""synthetic_eval's paper protocol: each query's ground-truth-pose crop goes to the engine without box or K, and
the viewpoint of the answer is judged against the query's; the template set's metric crop scales with the object."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from model_export.synthetic_eval import PAPER_BOX_DIAMETERS, SyntheticQueries, paper_spec, run_paper_protocol
from service.config import Settings
from service.engine.geometry.rotations import rotation_between


class _CropReadingEngine:
    """Answers from the crop alone: the query's index is the value of every pixel of its image, so the crop's
    centre shows it; the answer is the truthful viewpoint (the query's rotation seen with the object on the
    optical axis), or turned 20° off it, or another object's."""

    def __init__(self, queries: SyntheticQueries, mode: str):
        self.queries, self.mode, self.calls = queries, mode, []
        self.model = SimpleNamespace(input_size=64)

    def templates(self, name):
        return SimpleNamespace(meta={"diameter_mm": 100.0})

    def estimate(self, image, bbox, K):
        self.calls.append((image.shape, bbox, K))
        i = int(image[32, 32, 0])
        q = self.queries
        to_axis = rotation_between(q.t_m2c_mm[i], np.array([0.0, 0.0, 1.0]))
        R = to_axis @ q.R_m2c[i]
        if self.mode == "off":
            R = rotation_between(np.array([0.0, 0.0, 1.0]), np.array([np.sin(np.deg2rad(20)), 0.0,
                                                                       np.cos(np.deg2rad(20))])) @ R
        name = "other" if self.mode == "wrong class" else "thing"
        return SimpleNamespace(best=SimpleNamespace(object_id=name, R_m2c=R))


def _queries(n: int = 5) -> SyntheticQueries:
    images = np.repeat(np.arange(n, dtype=np.uint8)[:, None, None, None], 3, axis=3)  # query i's pixels hold i
    images = np.ascontiguousarray(np.broadcast_to(images, (n, 240, 240, 3)))
    rng = np.random.default_rng(0)
    rotations = np.stack([rotation_between(np.array([0.0, 0.0, 1.0]), rng.normal(size=3)) for _ in range(n)])
    translations = np.array([[20.0 * i - 40, 10.0, 600.0] for i in range(n)])  # off the optical axis
    boxes = np.tile([80.0, 80.0, 80.0, 80.0], (n, 1))
    return SyntheticQueries(images, np.array([[500.0, 0, 120], [0, 500.0, 120], [0, 0, 1]]), rotations,
                            translations, boxes, boxes)


@pytest.mark.parametrize("mode, acc15, median", [("truthful", 100.0, 0.0), ("off", 0.0, 20.0),
                                                  ("wrong class", 0.0, float("nan"))])
def test_the_paper_protocol_judges_the_viewpoint_of_the_crops_answer(mode, acc15, median):
    queries = _queries()
    engine = _CropReadingEngine(queries, mode)
    result = run_paper_protocol(engine, {"thing": queries})
    assert result["queries"] == 5 and result["acc15"] == acc15
    assert result["class"] == (0.0 if mode == "wrong class" else 100.0)
    assert result["median_deg"] == pytest.approx(median, abs=0.1, nan_ok=True)
    assert all(call == ((64, 64, 3), None, None) for call in engine.calls)


def test_the_paper_template_set_scales_its_metric_crop_with_the_object():
    settings = Settings()
    small, large = paper_spec(settings, 50.0), paper_spec(settings, 400.0)
    assert small.metric_crop_mm == pytest.approx(PAPER_BOX_DIAMETERS * 50.0)
    assert large.metric_crop_mm == pytest.approx(PAPER_BOX_DIAMETERS * 400.0)
    assert small.views == large.views == "upper-2" and small.inplane_step_deg == 360.0
