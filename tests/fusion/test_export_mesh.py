"""COLMAP workspace export (round trip through pycolmap.stereo_fusion) and Poisson meshing."""

from __future__ import annotations

import shutil

import numpy as np
import open3d as o3d
import pycolmap
import pytest
import torch

from aacvp_cli.config import FusionConfig
from aacvp_cli.errors import InputError
from aacvp_cli.fusion.colmap_export import export_colmap_workspace
from aacvp_cli.fusion.fuse import run_fusion
from aacvp_cli.fusion.mesh import poisson_mesh
from aacvp_cli.fusion.normals import normal_map
from aacvp_cli.io.colmap_dense import read_depth_map, read_normal_map
from aacvp_cli.io.ply import read_ply, write_ply
from aacvp_cli.scene.colmap import load_scene
from tests.fusion.scenes import gt_run, surface_distance


def distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from every point of ``a`` to its nearest point of ``b``."""
    def cloud(xyz):
        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))

    return np.asarray(cloud(a).compute_point_cloud_distance(cloud(b)))


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    run = gt_run(tmp_path_factory.mktemp("gt"), seed=3, num_views=6)
    ours = run_fusion(run.project, run.out, FusionConfig())
    workspace = tmp_path_factory.mktemp("workspace")
    export_colmap_workspace(load_scene(run.project), run.out, workspace)
    return run, read_ply(ours.cloud), workspace


def test_workspace_files(exported):
    run, _, workspace = exported
    name = run.scene.names[0]
    depth = read_depth_map(workspace / "stereo" / "depth_maps" / f"{name}.geometric.bin")
    assert np.array_equal(depth, run.depths[0])
    normals = read_normal_map(workspace / "stereo" / "normal_maps" / f"{name}.geometric.bin")
    assert np.allclose(normals, normal_map(torch.from_numpy(depth), run.scene.K[0]).numpy())
    rec = pycolmap.Reconstruction(str(workspace / "sparse"))
    assert len(rec.images) == 6 and len(rec.cameras) == 6 and len(rec.points3D) > 100
    image = next(im for im in rec.images.values() if im.name == name)
    K = run.scene.K[0]
    # COLMAP's dense code puts pixel centres at integers: principal point - 0.5.
    assert np.allclose(rec.cameras[image.camera_id].params,
                       [K[0, 0], K[1, 1], K[0, 2] - 0.5, K[1, 2] - 0.5])
    lines = (workspace / "stereo" / "patch-match.cfg").read_text().splitlines()
    assert lines[0] == name and len(lines[1].split(", ")) == 5
    assert (workspace / "stereo" / "fusion.cfg").read_text().split() == run.scene.names
    source = run.project / "images" / name
    assert (workspace / "images" / name).read_bytes() == source.read_bytes()


def test_pycolmap_stereo_fusion_of_the_export_matches_ours(exported, tmp_path):
    run, ours, workspace = exported
    options = pycolmap.StereoFusionOptions(num_threads=1, min_num_pixels=4,
                                           max_reproj_error=1.0, max_depth_error=0.01)
    pycolmap.stereo_fusion(str(tmp_path / "fused.ply"), str(workspace),
                           input_type="geometric", options=options, output_type="ply")
    theirs = read_ply(tmp_path / "fused.ply")
    assert len(theirs) > 0.3 * len(ours)
    size = run.size
    # COLMAP's points lie on the true surface (the export's cameras and maps are right) ...
    truth = surface_distance(run.scene, theirs.xyz)
    assert np.median(truth[np.isfinite(truth)]) < 1e-4 * size
    # ... where ours are: every one of ours has a COLMAP point nearby, and COLMAP's points
    # mostly have one of ours (COLMAP also keeps pixels seen by fewer images).
    assert np.quantile(distances(ours.xyz, theirs.xyz), 0.99) < 0.01 * size
    assert np.median(distances(theirs.xyz, ours.xyz)) < 1e-3 * size


def test_cloud_and_visibility_go_where_colmap_looks_and_match_colmaps_own(exported, tmp_path):
    """The export holds fused.ply(.vis) with indices into its own images; COLMAP's own fusion
    of the workspace writes the same format, read back here, with the same index meaning."""
    from aacvp_cli.geometry.camera import world_to_pixels
    from aacvp_cli.io.vis import read_vis

    run, ours, workspace = exported
    assert read_ply(workspace / "fused.ply").xyz.shape == ours.xyz.shape
    options = pycolmap.StereoFusionOptions(num_threads=1, min_num_pixels=4,
                                           max_reproj_error=1.0, max_depth_error=0.01)
    pycolmap.stereo_fusion(str(tmp_path / "fused.ply"), str(workspace),
                           input_type="geometric", options=options, output_type="ply")
    rec = pycolmap.Reconstruction(str(workspace / "sparse"))
    order = [rec.images[i] for i in sorted(rec.images)]
    for cloud, vis in ((workspace / "fused.ply", workspace / "fused.ply.vis"),
                       (tmp_path / "fused.ply", tmp_path / "fused.ply.vis")):
        xyz, rows = read_ply(cloud).xyz.astype(np.float64), read_vis(vis)
        assert len(rows) == len(xyz)
        hits = []
        for k in range(0, len(xyz), max(1, len(xyz) // 500)):
            for index in rows[k]:
                image = order[index]
                view = run.scene.names.index(image.name)
                pose = image.cam_from_world().matrix()
                uv, z = world_to_pixels(xyz[k:k + 1], run.scene.K[view], pose)
                col, row = int(uv[0, 0]), int(uv[0, 1])
                depth = run.depths[view][min(max(row, 0), 119), min(max(col, 0), 159)]
                hits.append(abs(depth - z[0]) < 0.01 * z[0])
        assert np.mean(hits) > 0.95, (cloud, np.mean(hits))


def test_export_without_depth_maps(tmp_path, exported):
    run, _, _ = exported
    with pytest.raises(InputError, match="No depth maps"):
        export_colmap_workspace(load_scene(run.project), tmp_path / "empty", tmp_path / "ws")


def sphere_cloud(count: int = 4000, radius: float = 2.0):
    rng = np.random.default_rng(0)
    normals = rng.normal(size=(count, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    colors = np.full((count, 3), 200, np.uint8)
    return normals * radius, normals, colors


def test_poisson_mesh_of_a_sphere(tmp_path):
    xyz, normals, colors = sphere_cloud()
    write_ply(tmp_path / "sphere.ply", xyz, normals, colors)
    result = poisson_mesh(tmp_path / "sphere.ply", tmp_path / "mesh.ply", depth=6, trim=0.05)
    mesh = o3d.io.read_triangle_mesh(str(tmp_path / "mesh.ply"))
    vertices = np.asarray(mesh.vertices)
    assert result.triangles == len(mesh.triangles) > 1000 and result.removed > 0
    assert np.abs(np.linalg.norm(vertices, axis=1) - 2.0).max() < 0.1
    assert not list(tmp_path.glob(".*"))


def test_mesh_errors(tmp_path):
    xyz, normals, colors = sphere_cloud(50)
    write_ply(tmp_path / "few.ply", xyz, normals, colors)
    with pytest.raises(InputError, match="at least 100"):
        poisson_mesh(tmp_path / "few.ply", tmp_path / "mesh.ply")
    with pytest.raises(InputError, match="--trim"):
        poisson_mesh(tmp_path / "few.ply", tmp_path / "mesh.ply", trim=1.5)


def test_text_model_matches_the_binary_one(exported, tmp_path):
    _, _, workspace = exported
    text = tmp_path / "text"
    text.mkdir()
    for name in ("cameras", "images", "points3D"):
        shutil.copy(workspace / "sparse" / f"{name}.txt", text)
    binary, parsed = pycolmap.Reconstruction(str(workspace / "sparse")), \
        pycolmap.Reconstruction(str(text))
    assert len(parsed.images) == len(binary.images) and len(parsed.points3D) == len(
        binary.points3D)
    for image_id, image in binary.images.items():
        other = parsed.images[image_id]
        assert other.name == image.name
        assert np.allclose(other.cam_from_world().matrix(), image.cam_from_world().matrix())
        assert np.allclose(parsed.cameras[other.camera_id].params,
                           binary.cameras[image.camera_id].params)
        assert len(other.points2D) == len(image.points2D)
