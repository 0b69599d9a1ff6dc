"""A fruit instance kept as the crop of its box."""

import numpy as np
import pytest

from pomona.errors import InputError
from pomona.segment2d import Instance
from pomona.video.crops import CropInstance


def test_a_cropped_instance_gives_back_the_full_mask_and_box():
    mask = np.zeros((90, 160), bool)
    mask[20:31, 100:117] = True
    mask[25, 99] = True
    c = CropInstance.from_mask(mask, 0.8, "apple")
    ref = Instance.from_mask(mask, 0.8, "apple")
    assert c.crop.shape == (11, 18) and c.origin == (20, 99)
    assert np.array_equal(c.mask, mask) and c.mask.shape == (90, 160)
    assert np.array_equal(c.box_xyxy, ref.box_xyxy) and c.area == ref.area == mask.sum()
    assert c.score == 0.8 and c.label == "apple"
    with pytest.raises(InputError, match="empty"):
        CropInstance.from_mask(np.zeros((4, 4), bool), 0.5)


def test_an_instance_from_a_window_is_that_of_its_full_mask():
    mask = np.zeros((90, 160), bool)
    mask[20:31, 100:117] = True
    mask[40, 150] = True
    window = mask[15:60, 90:160]
    a = CropInstance.from_crop(window, (15, 90), (90, 160), 0.7, "apple")
    b = CropInstance.from_mask(mask, 0.7, "apple")
    assert a.origin == b.origin == (20, 100) and np.array_equal(a.crop, b.crop)
    assert a.shape == (90, 160) and np.array_equal(a.mask, mask)
    with pytest.raises(InputError, match="empty"):
        CropInstance.from_crop(np.zeros((4, 4), bool), (0, 0), (9, 9), 0.5)


def test_a_cropped_instance_covers_the_pixels_of_its_full_mask():
    rng = np.random.default_rng(3)
    mask = np.zeros((90, 160), bool)
    mask[20:31, 100:117] = True
    mask[25, 99] = True
    c = CropInstance.from_mask(mask, 0.8)
    uv = np.column_stack([rng.integers(-5, 170, 4000), rng.integers(-5, 95, 4000)])
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < 160) & (uv[:, 1] >= 0) & (uv[:, 1] < 90)
    want = np.zeros(len(uv), bool)
    want[inside] = mask[uv[inside, 1], uv[inside, 0]]
    assert want.sum() > 20 and np.array_equal(c.covers(uv), want)
    assert np.array_equal(Instance.from_mask(mask, 0.8).covers(uv), want)
