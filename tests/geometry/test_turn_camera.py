"""turn_camera: a camera turned about its own centre, checked against OpenCV's projection."""

import cv2
import numpy as np

from aacvp_cli.geometry.camera import turn_camera


def _pose(rng):
    rotation, _ = cv2.Rodrigues(rng.normal(0, 1, (3, 1)))
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, rng.normal(0, 2, 3)
    return pose


def test_centre_stays_and_the_image_moves_by_f_tan_angle():
    rng = np.random.default_rng(3)
    pose = _pose(rng)
    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    angle = 0.002
    turned = turn_camera(pose, np.array([0.0, angle, 0.0]))
    centre = -pose[:3, :3].T @ pose[:3, 3]
    assert np.allclose(-turned[:3, :3].T @ turned[:3, 3], centre, atol=1e-12)
    # A world point on the original optical axis, projected by OpenCV through the turned pose:
    # a turn about the camera's y axis moves it along x by f tan(angle).
    point = centre + 5.0 * pose[2, :3]
    rvec, _ = cv2.Rodrigues(turned[:3, :3])
    uv, _ = cv2.projectPoints(point[None], rvec, turned[:3, 3], K, None)
    assert np.allclose(uv.ravel(), [320 + 600 * np.tan(angle), 240], atol=1e-6)


def test_3x4_pose_and_zero_turn():
    pose = _pose(np.random.default_rng(4))[:3]
    assert turn_camera(pose, np.zeros(3)).shape == (3, 4)
    assert np.allclose(turn_camera(pose, np.zeros(3)), pose)
