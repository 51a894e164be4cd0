"""Which sources see a reference pixel (geometry/visibility.py), on analytic scenes."""

import numpy as np

from aacvp_cli.geometry.visibility import (
    count_and_motion,
    motion_per_percent,
    seen_by,
    visible_count,
)

K = np.array([[50.0, 0.0, 32.0], [0.0, 50.0, 24.0], [0.0, 0.0, 1.0]])
H, W = 48, 64


def _pose(tx: float = 0.0) -> np.ndarray:
    """cam_from_world of a camera at x = tx looking down +z (no rotation)."""
    pose = np.eye(4)
    pose[0, 3] = -tx
    return pose


def test_the_same_camera_sees_every_pixel_with_depth():
    depth = np.full((H, W), 2.0)
    depth[0, 0] = 0.0  # unknown: never seen
    seen = seen_by(depth, K, _pose(), depth, K, _pose())
    assert seen.sum() == H * W - 1 and not seen[0, 0]


def test_a_shifted_source_loses_the_columns_that_leave_its_image():
    # plane at z = 2; a source 0.8 to the right sees a point of column u at u - f * 0.8 / 2
    # = u - 20 pixels: the 20 leftmost columns fall outside it.
    depth = np.full((H, W), 2.0)
    seen = seen_by(depth, K, _pose(), depth, K, _pose(0.8))
    assert not seen[:, :20].any() and seen[:, 20:].all()


def test_a_nearer_surface_in_the_source_hides_the_point():
    depth = np.full((H, W), 2.0)
    src = depth.copy()
    src[10:20, 30:40] = 1.0  # an occluder in front of the plane, seen by the source only
    seen = seen_by(depth, K, _pose(), src, K, _pose(0.8))
    # the hidden reference pixels are those that project into the occluder: columns 50..59
    assert not seen[10:20, 50:60].any()
    assert seen[10:20, 40:50].all() and seen[30:40, 50:60].all()
    # a surface within the tolerance (3 %) still counts as the same one
    near = depth * 1.02
    assert seen_by(depth, K, _pose(), near, K, _pose()).all()


def test_visible_count_adds_the_sources():
    depth = np.full((H, W), 2.0)
    sources = [(depth, K, _pose()), (depth, K, _pose(0.8)), (depth, K, _pose(-0.8))]
    count = visible_count(depth, K, _pose(), sources)
    assert count[:, 20:44].min() == 3  # the middle columns: every source
    assert (count[:, :20] == 2).all() and (count[:, 44:] == 2).all()


def test_motion_per_percent_is_the_disparity_change_of_the_widest_seeing_baseline():
    # plane at z = 2: a source at baseline b sees disparity f b / z; 1 % deeper moves the
    # point by f b / z * (1 - 1 / 1.01) pixels. The 0.8 source is the widest where it sees.
    depth = np.full((H, W), 2.0)
    sources = [(depth, K, _pose(0.2)), (depth, K, _pose(0.8))]
    motion = motion_per_percent(depth, K, _pose(), sources)
    wide, narrow = (50.0 * b / 2.0 * (1 - 1 / 1.01) for b in (0.8, 0.2))
    np.testing.assert_allclose(motion[:, 20:], wide, rtol=1e-6)
    np.testing.assert_allclose(motion[:, 5:20], narrow, rtol=1e-6)  # only the 0.2 one sees them
    assert (motion[:, :5] == 0).all()  # columns no source sees


def test_count_and_motion_equals_the_two_separate_answers():
    depth = np.full((H, W), 2.0)
    depth[10:20, 10:30] = 1.5  # a nearer box: hides part of the plane from the sources
    sources = [(depth, K, _pose(0.2)), (depth, K, _pose(0.8)), (depth, K, _pose(-0.5))]
    count, motion = count_and_motion(depth, K, _pose(), sources)
    np.testing.assert_array_equal(count, visible_count(depth, K, _pose(), sources))
    assert (motion[count == 0] == 0).all() and (motion[count > 0] > 0).all()
    assert count.min() < count.max()  # the case has pixels seen by fewer sources
