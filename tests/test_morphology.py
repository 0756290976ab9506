"""The shifted-array morphology equals scipy.ndimage bit for bit."""

import numpy as np
import pytest
from scipy import ndimage

from ctc_cad.tasks.morphology import box_max, dilate_cross, erode_cross

CROSS = ndimage.generate_binary_structure(3, 1)


def _masks():
    rng = np.random.default_rng(5)
    for shape in [(1, 1, 1), (1, 7, 5), (2, 3, 9), (6, 8, 7), (11, 4, 13)]:
        for p in (0.05, 0.5, 0.95):
            yield rng.random(shape) < p


@pytest.mark.parametrize("mask", list(_masks()))
def test_cross_matches_scipy(mask):
    for border in (False, True):
        want = ndimage.binary_erosion(mask, structure=CROSS, border_value=border)
        assert np.array_equal(erode_cross(mask, border_value=border), want)
    assert np.array_equal(dilate_cross(mask), ndimage.binary_dilation(mask, structure=CROSS))


@pytest.mark.parametrize("mask", list(_masks()))
def test_box_matches_scipy(mask):
    assert np.array_equal(
        box_max(mask, (1, 1, 1)), ndimage.binary_dilation(mask, structure=np.ones((3, 3, 3), bool))
    )
    labels = (np.random.default_rng(1).integers(0, 9, mask.shape) * mask).astype(np.int32)
    for radii in [(1, 2, 3), (0, 1, 0), (3, 3, 3), (5, 0, 2)]:
        want = labels
        for axis, r in enumerate(radii):
            if r:
                want = ndimage.maximum_filter1d(want, 2 * r + 1, axis=axis, mode="constant", cval=0)
        got = box_max(labels, radii)
        assert got.dtype == labels.dtype and np.array_equal(got, want)


def test_box_max_refuses_negative_values():
    with pytest.raises(ValueError, match="non-negative"):
        box_max(np.array([[[-1, 0]]]), (0, 0, 1))


@pytest.mark.parametrize("mask", list(_masks()))
def test_bounding_box_equals_argwhere_extremes(mask):
    from ctc_cad.tasks.morphology import bounding_box

    idx = np.argwhere(mask)
    got = bounding_box(mask)
    if len(idx) == 0:
        assert got is None
    else:
        assert np.array_equal(got[0], idx.min(axis=0)) and np.array_equal(got[1], idx.max(axis=0))
