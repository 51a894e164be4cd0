"""Random pinhole intrinsics and camera rigs that look at a common target.

Canonical scene units: the cameras sit about 1 unit from the target; the caller scales the whole
scene to metres afterwards. The world is z-up; cameras follow COLMAP (x right, y down, z forward).
"""

from __future__ import annotations

import numpy as np

#: Horizontal field of view range, degrees.
FOV_RANGE = (40.0, 75.0)
#: Angular step between neighbouring cameras as seen from the target, degrees.
STEP_RANGE = (3.5, 11.0)
#: Object captures (turntables, rings of a gantry): long lenses and wider steps.
OBJECT_FOV_RANGE = (8.0, 30.0)
OBJECT_STEP_RANGE = (7.0, 25.0)


def random_intrinsics(rng: np.random.Generator, width: int, height: int,
                      fov_range: tuple[float, float] = FOV_RANGE) -> np.ndarray:
    """(3, 3) K with a horizontal fov in ``fov_range`` (degrees) and a slightly off-centre
    principal point.

    Convention: COLMAP pixel centres at ``u + 0.5``; the image centre is ``(W / 2, H / 2)``.
    """
    fov = np.deg2rad(rng.uniform(*fov_range))
    fx = 0.5 * width / np.tan(0.5 * fov)
    fy = fx * rng.uniform(0.99, 1.01)
    cx = 0.5 * width + rng.uniform(-0.02, 0.02) * width
    cy = 0.5 * height + rng.uniform(-0.02, 0.02) * height
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def look_at(centre: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """(4, 4) cam_from_world of a camera at ``centre`` looking at ``target``, world z up."""
    forward = target - centre
    forward = forward / np.linalg.norm(forward)
    right = np.cross(np.array([0.0, 0.0, -1.0]), forward)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = np.cos(roll), np.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    cam_from_world = np.eye(4)
    cam_from_world[:3, :3] = np.stack([right, down, forward])
    cam_from_world[:3, 3] = -cam_from_world[:3, :3] @ centre
    return cam_from_world


def _angles(rng: np.random.Generator, num_views: int) -> tuple[np.ndarray, np.ndarray]:
    """Azimuths and elevations (radians) on an arc or a two-row jittered grid, in view order."""
    step = np.deg2rad(rng.uniform(*STEP_RANGE))
    elevation = np.deg2rad(rng.uniform(8.0, 35.0))
    if num_views >= 6 and rng.random() < 0.4:
        cols = int(np.ceil(num_views / 2))
        col = np.concatenate([np.arange(cols), np.arange(cols)[::-1]])[:num_views]
        row = (np.arange(num_views) >= cols).astype(np.float64)
        azimuth = (col - 0.5 * (cols - 1)) * step
        elev = elevation + (row - 0.5) * step
    else:
        azimuth = (np.arange(num_views) - 0.5 * (num_views - 1)) * step
        elev = np.full(num_views, elevation)
    jitter = 0.15 * step
    return azimuth + rng.normal(0, jitter, num_views), elev + rng.normal(0, jitter, num_views)


def random_rig(rng: np.random.Generator, num_views: int) -> tuple[np.ndarray, np.ndarray]:
    """Cameras about 1 unit from a target above the floor (z = 0), looking towards +y.

    Returns ``(cam_from_world (V, 4, 4), target (3,))``; neighbouring views are adjacent.
    """
    target = np.array([0.0, 0.0, rng.uniform(0.25, 0.6)])
    azimuth, elevation = _angles(rng, num_views)
    radius = rng.uniform(0.85, 1.15, num_views)
    offsets = np.stack(
        [
            np.sin(azimuth) * np.cos(elevation),
            -np.cos(azimuth) * np.cos(elevation),
            np.sin(elevation),
        ],
        axis=1,
    )
    centres = target + radius[:, None] * offsets
    centres[:, 2] = np.maximum(centres[:, 2], 0.08)
    poses = []
    for centre in centres:
        aim = target + rng.normal(0.0, 0.08, 3)
        poses.append(look_at(centre, aim, roll=np.deg2rad(rng.normal(0.0, 3.0))))
    return np.stack(poses), target


def ring_rig(rng: np.random.Generator, num_views: int, tan_half: float
             ) -> tuple[np.ndarray, np.ndarray]:
    """Cameras on an arc of a ring about 1 unit from a target at the origin, as a turntable or
    a gantry captures one object: ``OBJECT_STEP_RANGE`` apart, 5-45 degrees above the target.

    ``tan_half``: tangent of half the smaller field of view, which sizes the aim jitter. One rig
    in ten is upside down (roll of 180 degrees), as some gantry captures are.
    Returns ``(cam_from_world (V, 4, 4), target (3,))``; neighbouring views are adjacent.
    """
    target = np.zeros(3)
    step = np.deg2rad(rng.uniform(*OBJECT_STEP_RANGE))
    elevation = np.deg2rad(rng.uniform(5.0, 45.0))
    azimuth = (np.arange(num_views) - 0.5 * (num_views - 1)) * step
    azimuth = azimuth + rng.normal(0.0, 0.1 * step, num_views)
    elevations = elevation + rng.normal(0.0, 0.1 * step, num_views)
    radius = rng.uniform(0.97, 1.03, num_views)
    offsets = np.stack([np.sin(azimuth) * np.cos(elevations),
                        -np.cos(azimuth) * np.cos(elevations), np.sin(elevations)], axis=1)
    upside_down = np.pi if rng.random() < 0.1 else 0.0
    poses = []
    for centre in target + radius[:, None] * offsets:
        aim = target + rng.normal(0.0, 0.05 * tan_half, 3)
        roll = upside_down + np.deg2rad(rng.normal(0.0, 2.0))
        poses.append(look_at(centre, aim, roll=roll))
    return np.stack(poses), target


def camera_centres(cam_from_world: np.ndarray) -> np.ndarray:
    """(V, 3) world positions of the camera centres."""
    rotation, translation = cam_from_world[:, :3, :3], cam_from_world[:, :3, 3]
    return -np.einsum("vji,vj->vi", rotation, translation)
