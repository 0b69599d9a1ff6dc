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
