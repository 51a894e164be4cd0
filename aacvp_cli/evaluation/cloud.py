"""``aacvp eval cloud``: a point cloud against a reference cloud or mesh.

Accuracy is the distance of each predicted point to the nearest reference point, completeness
the distance of each reference point to the nearest predicted point (a mesh reference is
sampled uniformly first). Mean and median are over distances up to ``max_dist`` (the outlier
cut-off, DTU style; the share above it is reported); overall is (accuracy + completeness) / 2
as in the AACVP-MVSNet paper. Precision and recall are the shares of predicted / reference
points within ``threshold`` and F-score their harmonic mean (Tanks and Temples style).

Nearest neighbours come from open3d's nanoflann index, with both clouds sorted along a Morton
curve first (about 4x faster than random order on a CPU): millions of points in seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aacvp_cli.errors import InputError

MESH_SUFFIXES = (".obj", ".stl", ".off", ".gltf", ".glb")
#: Points sampled on a reference mesh by default.
MESH_SAMPLES = 1_000_000
#: Queries per nearest-neighbour call (bounds the memory of the result tensors).
QUERY_CHUNK = 2_000_000
#: Default F-score threshold as a share of the reference's bounding-box diagonal.
AUTO_THRESHOLD = 0.005


def _ply_faces(path: Path) -> int:
    with open(path, "rb") as handle:
        head = handle.read(1 << 16)
    end = head.find(b"end_header")
    for line in head[: max(end, 0)].decode("ascii", errors="replace").splitlines():
        words = line.split()
        if words[:2] == ["element", "face"] and len(words) > 2 and words[2].isdigit():
            return int(words[2])
    return 0


def is_mesh(path: Path) -> bool:
    """True for a mesh file (a PLY with faces, or OBJ/STL/OFF/glTF)."""
    suffix = path.suffix.lower()
    return suffix in MESH_SUFFIXES or (suffix == ".ply" and _ply_faces(path) > 0)


def load_points(path: Path, samples: int = MESH_SAMPLES, seed: int = 0) -> tuple[np.ndarray, str]:
    """``((N, 3) float64 points, "cloud" | "mesh")``; a mesh is sampled with ``samples`` points.

    ``InputError`` when the file is missing, unreadable or holds no points.
    """
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise InputError(f"The file {path} does not exist; pass a .ply point cloud or mesh.")
    if is_mesh(path):
        mesh = o3d.io.read_triangle_mesh(str(path))
        if len(mesh.triangles) == 0:
            raise InputError(f"The mesh {path} has no triangles (or cannot be read).")
        o3d.utility.random.seed(seed)
        cloud = mesh.sample_points_uniformly(number_of_points=int(samples))
        kind = "mesh"
    else:
        cloud = o3d.io.read_point_cloud(str(path))
        kind = "cloud"
    xyz = np.asarray(cloud.points, dtype=np.float64)
    if len(xyz) == 0:
        raise InputError(f"{path} holds no points (empty or unreadable); check the file.")
    keep = np.isfinite(xyz).all(axis=1)
    if not keep.all():
        xyz = xyz[keep]
    return xyz, kind


def crop(xyz: np.ndarray, bbox: tuple[float, ...] | None) -> np.ndarray:
    """Points inside ``bbox = (xmin, ymin, zmin, xmax, ymax, zmax)`` (all when None)."""
    if bbox is None:
        return xyz
    low, high = np.asarray(bbox[:3]), np.asarray(bbox[3:])
    if not np.all(high > low):
        raise InputError(f"--bbox needs xmin ymin zmin xmax ymax zmax with max > min (got {bbox}).")
    return xyz[np.all((xyz >= low) & (xyz <= high), axis=1)]


def morton_order(xyz: np.ndarray, bits: int = 10) -> np.ndarray:
    """Indices that sort points along a 3D Morton (Z-order) curve on a ``2**bits`` grid."""
    low = xyz.min(axis=0)
    extent = max(float(np.ptp(xyz, axis=0).max()), 1e-30)
    q = ((xyz - low) / extent * (2**bits - 1)).astype(np.uint64)

    def spread(v):
        v = (v | (v << np.uint64(16))) & np.uint64(0x030000FF)
        v = (v | (v << np.uint64(8))) & np.uint64(0x0300F00F)
        v = (v | (v << np.uint64(4))) & np.uint64(0x030C30C3)
        return (v | (v << np.uint64(2))) & np.uint64(0x09249249)

    code = spread(q[:, 0]) | (spread(q[:, 1]) << np.uint64(1)) | (spread(q[:, 2]) << np.uint64(2))
    return np.argsort(code, kind="stable")


def nearest_distances(query: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(Nq,) Euclidean distance of each query point to its nearest target point.

    Coordinates are centred on the target and searched in float32 (faster; the error is about
    1e-7 of the clouds' extent).
    """
    import open3d as o3d

    centre = target.mean(axis=0)
    target_sorted = np.ascontiguousarray(target[morton_order(target)] - centre, dtype=np.float32)
    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(target_sorted))
    if not nns.knn_index():
        raise RuntimeError("open3d could not build the nearest-neighbour index")
    order = morton_order(query)
    out = np.empty(len(query), dtype=np.float64)
    for start in range(0, len(query), QUERY_CHUNK):
        rows = order[start:start + QUERY_CHUNK]
        chunk = np.ascontiguousarray(query[rows] - centre, dtype=np.float32)
        _, sq = nns.knn_search(o3d.core.Tensor(chunk), 1)
        out[rows] = np.sqrt(np.maximum(sq.numpy()[:, 0].astype(np.float64), 0.0))
    return out


@dataclass
class CloudResult:
    """Distances both ways and the settings they were summarised with."""

    accuracy: np.ndarray  # (N_pred,) prediction -> reference
    completeness: np.ndarray  # (N_ref,) reference -> prediction
    threshold: float
    max_dist: float | None
    reference_kind: str = "cloud"
    threshold_auto: bool = False

    def summary(self) -> dict:
        acc, comp = _stats(self.accuracy, self.max_dist), _stats(self.completeness, self.max_dist)
        precision = float(np.mean(self.accuracy < self.threshold))
        recall = float(np.mean(self.completeness < self.threshold))
        f_score = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
        return {
            "pred_points": int(len(self.accuracy)), "ref_points": int(len(self.completeness)),
            "reference": self.reference_kind,
            "accuracy_mean": acc[0], "accuracy_median": acc[1], "accuracy_outliers": acc[2],
            "completeness_mean": comp[0], "completeness_median": comp[1],
            "completeness_outliers": comp[2], "overall": (acc[0] + comp[0]) / 2,
            "threshold": self.threshold, "threshold_auto": self.threshold_auto,
            "max_dist": self.max_dist,
            "precision": precision, "recall": recall, "f_score": f_score,
        }


def _stats(dist: np.ndarray, max_dist: float | None) -> tuple[float, float, float]:
    """(mean, median, share above ``max_dist``) of distances up to the cut-off."""
    kept = dist if max_dist is None else dist[dist <= max_dist]
    if kept.size == 0:
        return math.nan, math.nan, 1.0
    return float(kept.mean()), float(np.median(kept)), 1.0 - kept.size / dist.size


def evaluate_cloud(pred: Path, ref: Path, threshold: float | None = None,
                   max_dist: float | None = None, bbox=None,
                   samples: int = MESH_SAMPLES) -> tuple[CloudResult, np.ndarray, np.ndarray]:
    """``(result, pred points, reference points)`` after the optional bbox crop."""
    for name, value in (("--threshold", threshold), ("--max-dist", max_dist)):
        if value is not None and not value > 0:
            raise InputError(f"{name} must be positive (got {value}).")
    pred_xyz, _ = load_points(pred)
    ref_xyz, kind = load_points(ref, samples)
    pred_xyz, ref_xyz = crop(pred_xyz, bbox), crop(ref_xyz, bbox)
    for path, xyz in ((pred, pred_xyz), (ref, ref_xyz)):
        if len(xyz) == 0:
            raise InputError(f"No point of {path} is inside the --bbox; check its corners.")
    auto = threshold is None
    if auto:
        diagonal = float(np.linalg.norm(np.ptp(ref_xyz, axis=0)))
        threshold = AUTO_THRESHOLD * diagonal if diagonal > 0 else 1.0
    result = CloudResult(accuracy=nearest_distances(pred_xyz, ref_xyz),
                         completeness=nearest_distances(ref_xyz, pred_xyz),
                         threshold=float(threshold), max_dist=max_dist,
                         reference_kind=kind, threshold_auto=auto)
    return result, pred_xyz, ref_xyz


@dataclass
class CloudEvaluation:
    """What :func:`cloud_evaluation` measured: the :class:`CloudResult`, its summary (with
    ``"plots"``, the written paths as strings, when plots were asked for) and those paths."""

    result: CloudResult
    summary: dict
    plots: list[Path]


def cloud_evaluation(pred: Path, ref: Path, threshold: float | None = None,
                     max_dist: float | None = None, bbox: tuple[float, ...] | None = None,
                     samples: int = MESH_SAMPLES, plot: Path | None = None,
                     plot_camera: str | None = None,
                     project: Path = Path(".")) -> CloudEvaluation:
    """The step of ``aacvp eval cloud``: :func:`evaluate_cloud`, and with ``plot`` (a folder)
    ``histogram.png`` and ``error.png`` in it, the latter drawn through the camera of the
    registered image ``plot_camera`` (name or id) of ``project`` when given (checked first)."""
    camera = None
    if plot_camera is not None:
        from aacvp_cli.evaluation.cloud_plot import image_camera

        camera = image_camera(project, plot_camera)
    if plot is not None:
        from aacvp_cli.io.atomic import ensure_writable_dir

        ensure_writable_dir(plot)
    result, pred_xyz, ref_xyz = evaluate_cloud(pred, ref, threshold=threshold, max_dist=max_dist,
                                               bbox=bbox, samples=samples)
    summary = result.summary()
    plots: list[Path] = []
    if plot is not None:
        from aacvp_cli.evaluation.cloud_plot import write_error_image, write_histogram

        plots = [Path(plot) / "histogram.png", Path(plot) / "error.png"]
        write_histogram(plots[0], result.accuracy, result.completeness, result.threshold,
                        max_dist)
        write_error_image(plots[1], pred_xyz, result.accuracy, ref_xyz, result.completeness,
                          result.threshold, camera)
        summary["plots"] = [str(path) for path in plots]
    return CloudEvaluation(result, summary, plots)
