import numpy as np
import pytest

from pomona.voxels import voxel_groups


@pytest.mark.parametrize("scale", [3, 50, 2**40])
def test_voxel_groups_are_numpys_unique_rows(scale):
    # Signed keys, repeated voxels; the largest scale overflows one int64 per voxel and takes
    # the fallback. Same groups, same order, same first indices as np.unique(axis=0).
    rng = np.random.default_rng(scale)
    keys = rng.integers(-scale, scale, size=(500, 3))
    keys = np.concatenate([keys, keys[::3]])
    first, inverse, counts = voxel_groups(keys)
    _, f2, i2, c2 = np.unique(
        keys, axis=0, return_index=True, return_inverse=True, return_counts=True
    )
    np.testing.assert_array_equal(first, f2)
    np.testing.assert_array_equal(inverse, i2.reshape(-1))
    np.testing.assert_array_equal(counts, c2)


def test_voxel_groups_of_nothing():
    first, inverse, counts = voxel_groups(np.zeros((0, 3)))
    assert first.shape == inverse.shape == counts.shape == (0,)
