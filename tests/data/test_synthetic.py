"""Synthetic scenes: determinism, exact z-depth, cross-view consistency, COLMAP output."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from aacvp_cli.data import meshes
from aacvp_cli.data.cameras import look_at
from aacvp_cli.data.layout import SceneObject, World
from aacvp_cli.data.render import Renderer
from aacvp_cli.data.synthetic import generate_scene, write_colmap_project
from aacvp_cli.data.textures import TextureBank, random_material
from aacvp_cli.io.colmap_writer import quaternion_wxyz
from aacvp_cli.io.pfm import read_pfm

SIZE = (64, 48)


@pytest.fixture(scope="module")
def scene():
    return generate_scene(7, num_views=4, size=SIZE)


def _bilinear(depth: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear sample of an (H, W) map at (n, 2) pixel positions (COLMAP pixel centres)."""
    x, y = uv[:, 0] - 0.5, uv[:, 1] - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    h, w = depth.shape
    x0, y0 = np.clip(x0, 0, w - 2), np.clip(y0, 0, h - 2)
    top = depth[y0, x0] * (1 - fx) + depth[y0, x0 + 1] * fx
    bottom = depth[y0 + 1, x0] * (1 - fx) + depth[y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy


def _unproject(K, cam_from_world, uv, depth):
    cam = np.column_stack([uv, np.ones(len(uv))]) @ np.linalg.inv(K).T * depth[:, None]
    return (cam - cam_from_world[:3, 3]) @ cam_from_world[:3, :3]


def _project(K, cam_from_world, points):
    cam = points @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    uvw = cam @ K.T
    return uvw[:, :2] / uvw[:, 2:], cam[:, 2]


def test_same_seed_same_scene_other_seed_other_scene(scene):
    again = generate_scene(7, num_views=4, size=SIZE)
    assert np.array_equal(scene.images, again.images)
    assert np.array_equal(scene.depths, again.depths)
    assert np.array_equal(scene.cam_from_world, again.cam_from_world)
    assert np.array_equal(scene.points, again.points)
    other = generate_scene(8, num_views=4, size=SIZE)
    assert not np.array_equal(scene.depths, other.depths)


def test_shapes_and_types(scene):
    v, (w, h) = 4, SIZE
    assert scene.names == ["0000.png", "0001.png", "0002.png", "0003.png"]
    assert scene.images.shape == (v, h, w, 3) and scene.images.dtype == np.uint8
    assert scene.depths.shape == (v, h, w) and scene.depths.dtype == np.float32
    assert scene.K.shape == (v, 3, 3) and scene.cam_from_world.shape == (v, 4, 4)
    assert np.all(scene.depths > 0), "the room encloses the cameras: every pixel has depth"
    assert len(scene.tracks) == len(scene.points) > 20
    assert all(len(t) >= 2 and t.dtype == np.int64 for t in scene.tracks)
    assert scene.images.std() > 10, "images are textured, not blank"


def test_fronto_parallel_wall_gives_constant_z_depth():
    rng = np.random.default_rng(0)
    distance = 3.0
    corners = np.array(
        [[-50, -50, distance], [50, -50, distance], [50, 50, distance], [-50, 50, distance]], float
    )
    vertices, triangles = meshes.quad(corners)
    world = World(
        vertices=vertices.astype(np.float32),
        triangles=triangles.astype(np.uint32),
        normals=meshes.vertex_normals(vertices, triangles).astype(np.float32),
        triangle_object=np.zeros(2, np.int32),
        objects=[SceneObject(np.eye(3), np.zeros(3), random_material(rng, 1.0))],
        bank=TextureBank(rng),
        light=np.array([0, 0, -1], np.float32),
        ambient=0.3,
    )
    K = np.array([[40.0, 0, 32], [0, 40.0, 24], [0, 0, 1]])
    depth = Renderer(world).depth(K, np.eye(4), (64, 48))
    # Ray length would grow towards the corners (by up to 1/cos of the half-diagonal angle).
    np.testing.assert_allclose(depth, distance, rtol=1e-6)


def test_surface_point_lands_on_matching_depths_in_two_views(scene):
    K, poses, depths = scene.K, scene.cam_from_world, scene.depths
    h, w = depths.shape[1:]
    v, u = np.mgrid[0:h, 0:w]
    uv = np.column_stack([u.ravel() + 0.5, v.ravel() + 0.5])
    points = _unproject(K[0], poses[0], uv, depths[0].ravel().astype(np.float64))
    uv1, z1 = _project(K[1], poses[1], points)
    inside = (uv1[:, 0] > 1) & (uv1[:, 0] < w - 1) & (uv1[:, 1] > 1) & (uv1[:, 1] < h - 1)
    assert inside.mean() > 0.3
    # Inverse depth is affine in the pixel coordinates on a plane: interpolating it is exact
    # on planar surfaces, so a half-pixel convention slip would show up at once.
    sampled = 1.0 / _bilinear(1.0 / depths[1], uv1[inside])
    rel = (sampled - z1[inside]) / z1[inside]
    matched = np.abs(rel) < 1e-3
    # Most points are visible in both views and agree to interpolation accuracy; the rest are
    # occluded in view 1 (something nearer: rel < 0) or sit on depth edges.
    assert matched.mean() > 0.25
    assert np.median(np.abs(rel[matched])) < 2e-5
    # Seeing through: all four pixels around the projection are farther than the point.
    x0 = np.clip(np.floor(uv1[inside, 0] - 0.5).astype(int), 0, w - 2)
    y0 = np.clip(np.floor(uv1[inside, 1] - 0.5).astype(int), 0, h - 2)
    around = np.stack([depths[1][y0 + dy, x0 + dx] for dy in (0, 1) for dx in (0, 1)])
    behind = around.min(axis=0) > z1[inside] * 1.02
    assert behind.mean() < 0.01, "view 1 must not see through surfaces seen by view 0"


def test_sparse_points_lie_on_the_surfaces_they_are_seen_on(scene):
    h, w = scene.depths.shape[1:]
    errors = []
    for point, track in zip(scene.points, scene.tracks, strict=True):
        for view in track:
            uv, z = _project(scene.K[view], scene.cam_from_world[view], point[None])
            assert -2 <= uv[0, 0] < w + 2 and -2 <= uv[0, 1] < h + 2 and z[0] > 0
            errors.append(abs(_bilinear(scene.depths[view], uv)[0] - z[0]) / z[0])
    assert np.median(errors) < 0.01


def test_written_project_loads_with_pycolmap(scene, tmp_path):
    out = write_colmap_project(scene, tmp_path / "project")
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert rec.num_reg_images() == 4
    assert rec.num_points3D() == len(scene.points)
    by_name = {image.name: image for image in rec.images.values()}
    assert sorted(by_name) == scene.names
    for index, name in enumerate(scene.names):
        image = by_name[name]
        pose = image.cam_from_world()
        np.testing.assert_allclose(pose.matrix(), scene.cam_from_world[index, :3], atol=1e-9)
        camera = rec.cameras[image.camera_id]
        assert camera.model == pycolmap.CameraModelId.PINHOLE
        assert (camera.width, camera.height) == SIZE
        np.testing.assert_allclose(camera.calibration_matrix(), scene.K[index], atol=1e-9)
        assert (out / "images" / name).is_file()
        np.testing.assert_array_equal(
            read_pfm(out / "gt_depth" / f"{name}.pfm"), scene.depths[index]
        )
    for point in rec.points3D.values():
        assert point.track.length() >= 2
    assert rec.compute_mean_reprojection_error() < 2.0


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_quaternion_roundtrip(seed):
    from aacvp_cli.data.layout import random_rotation

    rotation = random_rotation(np.random.default_rng(seed))
    w, x, y, z = quaternion_wxyz(rotation)
    back = pycolmap.Rotation3d(np.array([x, y, z, w])).matrix()
    np.testing.assert_allclose(back, rotation, atol=1e-12)


def test_look_at_points_the_optical_axis_at_the_target():
    centre, target = np.array([1.0, -2.0, 0.5]), np.array([0.0, 0.5, 0.3])
    pose = look_at(centre, target)
    cam = pose[:3, :3] @ target + pose[:3, 3]
    np.testing.assert_allclose(cam[:2], 0, atol=1e-12)
    assert cam[2] > 0
    # World up (z) points up in the image (negative camera y).
    assert (pose[:3, :3] @ np.array([0, 0, 1.0]))[1] < 0


def test_same_seed_is_the_same_scene_at_any_size():
    small = generate_scene(3, num_views=2, size=(32, 24))
    large = generate_scene(3, num_views=2, size=(64, 48))
    np.testing.assert_allclose(large.cam_from_world, small.cam_from_world)
    # Pixel-centre convention: doubling the image size doubles the first two rows of K.
    np.testing.assert_allclose(large.K[:, :2], 2 * small.K[:, :2])
    assert large.info["metres_per_unit"] == small.info["metres_per_unit"]


def test_png16_depth_and_jpeg_images_roundtrip(scene, tmp_path):
    from dataclasses import replace

    from aacvp_cli.data.gt_depth import read_gt_depth

    jpeg = replace(scene, names=[n.replace(".png", ".jpg") for n in scene.names])
    out = write_colmap_project(jpeg, tmp_path / "p", depth_format="png16")
    assert (out / "images" / "0000.jpg").read_bytes()[:2] == b"\xff\xd8"
    step = scene.depths.max() / 65000
    for index, name in enumerate(jpeg.names):
        depth = read_gt_depth(out, name)
        assert np.abs(depth - scene.depths[index]).max() <= 0.51 * step
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert sorted(image.name for image in rec.images.values()) == jpeg.names
