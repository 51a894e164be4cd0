"""Export the depth maps of a run as a COLMAP dense workspace (``aacvp export colmap``).

Layout, as ``colmap image_undistorter`` + ``patch_match_stereo`` leave it, so that
``colmap stereo_fusion`` / ``pycolmap.stereo_fusion`` (``input_type="geometric"``),
``colmap poisson_mesher`` and OpenMVS's COLMAP importer read it::

    images/<name>                               the image, in the depth grid
    sparse/{cameras,images,points3D}.bin|txt    one PINHOLE camera per image (the grid's K)
    stereo/depth_maps/<name>.geometric.bin      depth, 0 where rejected (confidence, mask)
    stereo/normal_maps/<name>.geometric.bin     local-plane normals, camera frame
    stereo/patch-match.cfg                      each image and its fusion neighbours
    stereo/fusion.cfg                           the images to fuse
    fused.ply, fused.ply.vis                    the run's cloud (when fused) and, per point,
                                                the exported images that fused it

Sparse points keep their tracks; their 2D observations are their projections into the grid
(reprojection error 0) and their colour is grey.

Convention: COLMAP's dense code (patch match, ``fusion.cc``) treats integer pixel coordinates
as pixel centres (it lifts pixel ``(col, row)`` as ``(col d, row d, d)``), unlike its sparse
models (centres at ``+ 0.5``). So by default the exported cameras have their principal point
moved by -0.5 (as ``aacvp export mvsnet`` does), which makes COLMAP lift our depth maps to the
right rays; ``sfm_pixels=True`` keeps the sparse model's K. Normals face the camera (COLMAP's
sign).
"""

from __future__ import annotations

import io
import logging
import shutil
import struct
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from aacvp_cli.errors import InputError
from aacvp_cli.fusion.inputs import ViewInput, fusion_neighbours, load_view, plan_inputs
from aacvp_cli.fusion.normals import normal_map
from aacvp_cli.io.atomic import atomic_open, atomic_write_bytes, atomic_write_text
from aacvp_cli.io.colmap_dense import write_depth_map, write_normal_map
from aacvp_cli.io.colmap_writer import images_bin, points3d_bin, quaternion_wxyz
from aacvp_cli.io.layout import OutputLayout
from aacvp_cli.io.mvsnet import mvsnet_intrinsics
from aacvp_cli.io.views_json import read_views_json
from aacvp_cli.io.vis import pad_rows, read_vis, vis_path, write_vis
from aacvp_cli.scene.model import Scene

log = logging.getLogger(__name__)

PINHOLE_MODEL_ID = 1
GREY = (128, 128, 128)


def _cameras_bin(inputs: list[ViewInput], Ks: list[np.ndarray]) -> bytes:
    """One PINHOLE camera per exported image (ids 1..V), in its depth grid."""
    out = io.BytesIO()
    out.write(struct.pack("<Q", len(inputs)))
    for number, (view, K) in enumerate(zip(inputs, Ks, strict=True), start=1):
        out.write(struct.pack("<iiQQ", number, PINHOLE_MODEL_ID, view.width, view.height))
        out.write(struct.pack("<4d", K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    return out.getvalue()


def _observations(scene: Scene, inputs: list[ViewInput], Ks: list[np.ndarray]):
    """(points, tracks, points2d): sparse points seen by exported images, projected into them."""
    slot = {view.index: number for number, view in enumerate(inputs)}
    points2d: list[list[tuple]] = [[] for _ in inputs]
    keep, tracks = [], []
    for point, track in zip(scene.points, scene.tracks, strict=True):
        members = [slot[int(i)] for i in track if int(i) in slot]
        if len(members) < 2:
            continue
        entries = []
        for number in members:
            view = inputs[number]
            cam = view.cam_from_world[:3, :3] @ point + view.cam_from_world[:3, 3]
            u, v, w = Ks[number] @ cam
            entries.append((number + 1, len(points2d[number])))
            points2d[number].append((float(u / w), float(v / w), len(keep) + 1))
        keep.append(point)
        tracks.append(entries)
    return np.asarray(keep).reshape(-1, 3), tracks, points2d


def write_sparse(scene: Scene, inputs: list[ViewInput], sparse_dir: Path,
                 sfm_pixels: bool = False) -> None:
    """``cameras.bin``, ``images.bin``, ``points3D.bin`` of the exported images.

    Convention: K shifted to integer pixel centres unless ``sfm_pixels`` (module docstring).
    """
    Ks = [mvsnet_intrinsics(view.K, colmap_pixels=sfm_pixels) for view in inputs]
    points, tracks, points2d = _observations(scene, inputs, Ks)
    atomic_write_bytes(sparse_dir / "cameras.bin", _cameras_bin(inputs, Ks))
    atomic_write_bytes(sparse_dir / "images.bin", images_bin(
        [v.name for v in inputs], [v.cam_from_world for v in inputs], points2d))
    atomic_write_bytes(sparse_dir / "points3D.bin", points3d_bin(
        points, [GREY] * len(points), [0.0] * len(points), tracks))
    _write_text_model(sparse_dir, inputs, Ks, points, tracks, points2d)


def _write_text_model(sparse_dir: Path, inputs, Ks, points, tracks, points2d) -> None:
    """The same model as text (``cameras.txt``, ...), for readers without the binary format
    (older OpenMVS ``InterfaceCOLMAP``); COLMAP reads the binary files when both exist."""
    cameras = [f"{n} PINHOLE {v.width} {v.height} "
               + " ".join(repr(float(x)) for x in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
               for n, (v, K) in enumerate(zip(inputs, Ks, strict=True), start=1)]
    images = []
    for n, view in enumerate(inputs, start=1):
        q = quaternion_wxyz(view.cam_from_world[:3, :3])
        t = view.cam_from_world[:3, 3]
        images.append(" ".join(str(x) for x in (n, *q.tolist(), *t.tolist(), n, view.name)))
        images.append(" ".join(f"{x!r} {y!r} {pid}" for x, y, pid in points2d[n - 1]))  # floats
    rows = [" ".join(str(v) for v in (i, *p.tolist(), *GREY, 0.0, *(x for e in track for x in e)))
            for i, (p, track) in enumerate(zip(points, tracks, strict=True), start=1)]
    for name, lines in (("cameras", cameras), ("images", images), ("points3D", rows)):
        atomic_write_text(sparse_dir / f"{name}.txt", "\n".join(lines) + "\n")


def _write_image(view: ViewInput, colors: np.ndarray, target: Path) -> None:
    """The image file as it is when the grid is the full size, else re-encoded (same suffix)."""
    if (view.width, view.height) == view.image_size:
        with open(view.image_path, "rb") as src, atomic_open(target, "wb") as dst:
            shutil.copyfileobj(src, dst)
        return
    suffix = Path(view.name).suffix.lower() or ".png"
    ok, data = cv2.imencode(suffix, cv2.cvtColor(colors, cv2.COLOR_RGB2BGR))
    if not ok:
        raise InputError(f"Cannot encode {view.name} as {suffix}; rename the image to .png.")
    atomic_write_bytes(target, data.tobytes())


def _configs(inputs: list[ViewInput], neighbours: dict[int, list[int]], stereo: Path) -> None:
    names = {v.index: v.name for v in inputs}
    lines = []
    for view in inputs:
        lines += [view.name, ", ".join(names[i] for i in neighbours[view.index])]
    atomic_write_text(stereo / "patch-match.cfg", "\n".join(lines) + "\n")
    atomic_write_text(stereo / "fusion.cfg", "\n".join(v.name for v in inputs) + "\n")


def _copy_cloud(cloud: Path, inputs: list[ViewInput], target: Path) -> None:
    """Copy the run's cloud to ``target`` with its ``.vis``, the image indices rewritten to
    positions among the exported images (``inputs`` order, as ``sparse/`` holds them), where
    ``colmap delaunay_mesher`` and OpenMVS look for them. Nothing when the run has no cloud."""
    source_vis = vis_path(cloud)
    if not cloud.is_file():
        return
    with open(cloud, "rb") as source, atomic_open(target, "wb") as handle:
        shutil.copyfileobj(source, handle, 1 << 22)
    if not source_vis.is_file():
        log.warning("%s has no visibility file %s; fuse again to write one.", cloud,
                    source_vis.name)
        return
    visibility = pad_rows(read_vis(source_vis))
    position = np.full(max([v.index for v in inputs] + [int(visibility.max(initial=0))]) + 1,
                       -1, np.int64)
    position[[view.index for view in inputs]] = np.arange(len(inputs))
    write_vis(vis_path(target), np.where(visibility >= 0, position[visibility], -1))


def export_colmap_workspace(
    scene: Scene, run_dir: Path, out_dir: Path, min_conf: float = 0.1, num_neighbours: int = 10,
    mask_dir: Path | None = None, refs: list[str] | None = None, sfm_pixels: bool = False,
    on_image: Callable[[str], None] | None = None,
) -> Path:
    """Write the COLMAP dense workspace of the depth maps in ``run_dir``; returns ``out_dir``.

    Depth below ``min_conf`` (and outside ``mask_dir`` masks) is written as 0. Raises
    ``InputError`` when no image has a depth map. Convention: see the module docstring
    (``sfm_pixels``).
    """
    layout, out_dir = OutputLayout(Path(run_dir)), Path(out_dir)
    views = read_views_json(layout.views_json) if layout.views_json.is_file() else None
    _, inputs, missing = plan_inputs(scene, layout, views, refs)
    if not inputs:
        raise InputError(f"No depth maps in {layout.root / 'depth'} to export; run "
                         "`aacvp depth` first (or pass --run DIR).")
    if missing:
        log.warning("No depth map for %d images (%s); exporting the other %d.", len(missing),
                    ", ".join(missing[:5]) + (", ..." if len(missing) > 5 else ""), len(inputs))
    neighbours = fusion_neighbours(scene, inputs, inputs, num_neighbours)
    stereo = out_dir / "stereo"
    for view in inputs:
        loaded = load_view(view, min_conf, mask_dir)
        write_depth_map(stereo / "depth_maps" / f"{view.name}.geometric.bin",
                        loaded.depth.cpu().numpy())
        write_normal_map(stereo / "normal_maps" / f"{view.name}.geometric.bin",
                         normal_map(loaded.depth, view.K).cpu().numpy())
        _write_image(view, loaded.colors.cpu().numpy(), out_dir / "images" / view.name)
        if on_image is not None:
            on_image(view.name)
    write_sparse(scene, inputs, out_dir / "sparse", sfm_pixels)
    _configs(inputs, neighbours, stereo)
    _copy_cloud(layout.cloud, inputs, out_dir / "fused.ply")
    log.info("Exported %d depth maps as a COLMAP workspace to %s.", len(inputs), out_dir)
    return out_dir
