"""/pose on images of extreme shapes and boxes: a 4xx or a 200, with bounded memory (never a 500 or a 34 GB array)."""

from __future__ import annotations

import numpy as np
import pytest
from service_helpers import png_bytes


@pytest.mark.parametrize("shape, bbox", [
    ((1, 100_000), None),  # the whole 100000×1 image is the crop: padding first needed a 110,000² square
    ((20_000, 2), None),
    ((1, 100_000), "50000,0,1,1"),
    ((3_000, 3), "0,0,3,3000"),
    ((240, 320), "-1000,-800,1200,900"),  # 4× the image at most, mostly outside it
    ((240, 320), "319,239,1,1"),  # one pixel in the corner
])
def test_extreme_images_and_boxes_get_a_pose(served, shape, bbox):
    client, info = served
    image = np.full(shape + (3,), 150, np.uint8)
    data = {} if bbox is None else {"bbox": bbox}
    response = client.post("/pose", files={"image": ("odd.png", png_bytes(image))}, data=data)
    assert response.status_code == 200, response.text
    assert response.json()["object_id"] == info["id"]


@pytest.mark.parametrize("bbox", ["0,0,1281,10", "-5000,0,10,10", "0,0,0.5,4"])
def test_boxes_beyond_the_limits_are_422(served, bbox):
    client, _ = served
    response = client.post("/pose", files={"image": ("odd.png", png_bytes(np.zeros((10, 320, 3), np.uint8)))},
                           data={"bbox": bbox})
    assert response.status_code == 422, response.text
    assert response.json()["error"]["code"] == "invalid_bbox"
