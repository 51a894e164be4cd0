"""Open a COLMAP project with pycolmap and reduce it to a pinhole :class:`Scene`.

Accepted layouts (first match wins): a model folder given directly, ``PROJECT/sparse/0``,
``PROJECT/sparse``, ``PROJECT/sparse/<n>``, COLMAP's dense workspace ``PROJECT/dense/sparse``
or ``PROJECT/dense/<n>/sparse``; binary or text models. When ``PROJECT/sparse`` holds several
numbered models (the mapper split the photos), the one with the most registered images is
used, or ``sparse/<model>`` when asked for (:func:`choose_model`). Images come from the
``images/`` folder beside the ``sparse/`` folder, or ``--images``. Only registered images (with
a pose) are used. Cameras other than PINHOLE / SIMPLE_PINHOLE are undistorted once into
``<out>/undistorted/``.

Convention: COLMAP pixels (origin at the image corner, pixel centres at ``u + 0.5``).
"""

from __future__ import annotations

import contextlib
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aacvp_cli.errors import InputError
from aacvp_cli.io.images import check_size, image_size
from aacvp_cli.io.layout import default_output_dir
from aacvp_cli.scene.model import Scene, View

log = logging.getLogger(__name__)

MODEL_STEMS = ("cameras", "images", "points3D")
PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")
#: How many missing image names an error message lists.
MAX_NAMES_SHOWN = 5


@dataclass(frozen=True)
class ProjectPaths:
    """Where a project's pieces are.

    Attributes:
        root: the project folder (outputs default to ``root/aacvp``).
        model_dir: the folder with ``cameras``, ``images``, ``points3D`` (.bin or .txt).
        image_dir: the folder the image names are relative to.
    """

    root: Path
    model_dir: Path
    image_dir: Path


def is_model_dir(path: Path) -> bool:
    """True if ``path`` holds a complete binary or text COLMAP model."""
    return any(all((path / f"{stem}{ext}").is_file() for stem in MODEL_STEMS)
               for ext in (".bin", ".txt"))


def _numbered(folder: Path) -> list[Path]:
    if not folder.is_dir():
        return []
    subdirs = [p for p in folder.iterdir() if p.is_dir() and p.name.isdigit()]
    return sorted(subdirs, key=lambda p: int(p.name))


def _model_candidates(project: Path) -> list[Path]:
    """Model folders to try inside a project, in order of preference."""
    sparse, dense = project / "sparse", project / "dense"
    candidates = [sparse / "0", sparse, *_numbered(sparse), dense / "sparse"]
    candidates += [d / "sparse" for d in _numbered(dense)]
    return candidates


def _image_root(model_dir: Path) -> Path:
    """The folder whose ``images/`` belongs to a model folder (``X/sparse[/n]`` -> ``X``)."""
    if model_dir.name == "sparse":
        return model_dir.parent
    if model_dir.parent.name == "sparse":
        return model_dir.parent.parent
    return model_dir.parent


def _check_folder(project: Path) -> None:
    if not project.exists():
        raise InputError(f"The project path {project} does not exist.")
    if not project.is_dir():
        raise InputError(f"The project path {project} is not a folder.")


def sparse_models(project: Path) -> list[Path]:
    """The numbered model folders of ``project/sparse`` (``sparse/0``, ``sparse/1``...), by
    number."""
    return [p for p in _numbered(Path(project) / "sparse") if is_model_dir(p)]


def _header_count(model_dir: Path) -> int | None:
    """The image count the images file of a model states (None: it states none).

    COLMAP writes only registered images (those with a pose) into a model, so this is the
    number of registered images: ``images.bin`` starts with it, ``images.txt`` has it in its
    ``# Number of images: N`` comment. Binary files are what COLMAP reads first.
    """
    if all((model_dir / f"{stem}.bin").is_file() for stem in MODEL_STEMS):
        with (model_dir / "images.bin").open("rb") as binary:
            header = binary.read(8)
        return int.from_bytes(header, "little") if len(header) == 8 else None
    with (model_dir / "images.txt").open(encoding="utf-8", errors="replace") as text:
        for line in text:
            if not line.startswith("#"):
                return None
            label, _, rest = line[1:].partition(":")
            if label.strip().lower() == "number of images":
                count = rest.split(",")[0].strip()
                return int(count) if count.isdigit() else None
    return None


def registered_count(model_dir: Path) -> int:
    """How many registered images (with a pose) a model folder holds: read from the header of
    its images file, or from the whole model when the file states no count."""
    count = _header_count(Path(model_dir))
    return count if count is not None else len(registered_images(read_reconstruction(model_dir)))


def choose_model(project: Path, model: int | None = None) -> Path:
    """The path to open for ``project``: ``project/sparse/<model>`` when ``model`` is given
    (``InputError`` naming the models there when it is not a model folder); else, when
    ``project/sparse`` holds several numbered models, the one with the most registered images
    (ties: the lowest number), said in one log line; else ``project`` itself.

    A model folder ``PROJECT/sparse/<n>`` opens with the root and images of ``PROJECT``, so the
    path returned can stand for ``project`` in every step (and is chosen only once).
    """
    project = Path(project).expanduser()
    if model is None:
        if not project.is_dir() or is_model_dir(project):
            return project
        models = sparse_models(project)
        if len(models) < 2:
            return project
        counts = [registered_count(m) for m in models]
        best = max(range(len(models)), key=lambda i: (counts[i], -i))
        others = ", ".join(f"sparse/{m.name}: {c}"
                           for i, (m, c) in enumerate(zip(models, counts, strict=True))
                           if i != best)
        log.warning("sparse/ holds %d models; using sparse/%s, which has the most registered "
                    "images (%d; %s). Pass --model N to choose another.", len(models),
                    models[best].name, counts[best], others)
        return models[best]
    _check_folder(project)
    if is_model_dir(project):
        raise InputError(f"--model {model} picks a model of PROJECT/sparse/, but {project} is a "
                         "model folder itself; pass its project folder or leave out --model.")
    target = project / "sparse" / str(model)
    if is_model_dir(target):
        return target
    models = sparse_models(project)
    have = (f"its models are {', '.join(f'sparse/{m.name}' for m in models)}" if models
            else "it has no numbered model folder in sparse/")
    raise InputError(f"--model {model}: {target} is not a COLMAP model folder; {have}.")


def resolve_project(project: Path, images: Path | None = None,
                    model: int | None = None) -> ProjectPaths:
    """Find the model and image folders of a project path; ``InputError`` when there are none.

    ``model``: use ``sparse/<model>`` (default: see :func:`choose_model`).
    """
    project = Path(project).expanduser()
    _check_folder(project)
    chosen = choose_model(project, model)
    if is_model_dir(chosen):
        model_dir = chosen
        root = _image_root(chosen)
    else:
        found = [c for c in _model_candidates(project) if is_model_dir(c)]
        if not found:
            raise InputError(
                f"No COLMAP model found in {project}: expected sparse/0/, sparse/, dense/sparse/ "
                "or a folder with cameras, images and points3D (.bin or .txt)."
            )
        model_dir, root = found[0], project
    if images is not None:
        image_dir = Path(images).expanduser()
        if not image_dir.is_dir():
            raise InputError(f"The image folder {image_dir} given with --images does not exist.")
    else:
        image_dir = _image_root(model_dir) / "images"
        if not image_dir.is_dir():
            raise InputError(
                f"No image folder at {image_dir}; pass --images DIR with the project's images."
            )
    return ProjectPaths(root=root, model_dir=model_dir, image_dir=image_dir)


def read_reconstruction(model_dir: Path):
    """``pycolmap.Reconstruction`` of a model folder; ``InputError`` when it cannot be parsed."""
    import pycolmap

    try:
        return pycolmap.Reconstruction(str(model_dir))
    except Exception as exc:  # pycolmap raises ValueError/RuntimeError on broken files
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(
            f"Cannot read the COLMAP model in {model_dir} ({first_line}); "
            "check that the files are a complete model."
        ) from exc


def observations(image) -> tuple[np.ndarray, np.ndarray]:
    """``(xy, point_ids)`` of a ``pycolmap.Image``'s keypoints that observe a 3D point:
    (N, 2) float64 COLMAP pixels and (N,) int64 ids."""
    observed = [(p.xy, p.point3D_id) for p in image.points2D if p.has_point3D()]
    if not observed:
        return np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
    return (np.array([o[0] for o in observed], dtype=np.float64),
            np.array([o[1] for o in observed], dtype=np.int64))


def registered_images(rec) -> list:
    """The images of a reconstruction that have a pose, ordered by image id."""
    return sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.image_id)


def _check_files(images: list, image_dir: Path) -> None:
    missing = [im.name for im in images if not (image_dir / im.name).is_file()]
    if missing:
        shown = ", ".join(missing[:MAX_NAMES_SHOWN]) + (", ..." if len(missing) > MAX_NAMES_SHOWN
                                                         else "")
        raise InputError(
            f"{len(missing)} of {len(images)} registered images are missing from {image_dir}: "
            f"{shown}; pass --images DIR if they are elsewhere."
        )


def _needs_undistortion(rec, images: list) -> list[str]:
    models = {rec.cameras[im.camera_id].model.name for im in images}
    return sorted(m for m in models if m not in PINHOLE_MODELS)


def _build_views(rec, images: list, image_dir: Path, check_images: bool) -> list[View]:
    views = []
    for im in images:
        cam = rec.cameras[im.camera_id]
        path = image_dir / im.name
        if check_images:
            check_size(path, image_size(path), (cam.width, cam.height))
        cam_from_world = np.eye(4)
        cam_from_world[:3, :] = im.cam_from_world().matrix()
        views.append(View(image_id=int(im.image_id), name=im.name, path=path.resolve(),
                          K=np.asarray(cam.calibration_matrix(), dtype=np.float64),
                          cam_from_world=cam_from_world, width=int(cam.width),
                          height=int(cam.height)))
    return views


def _build_points(rec, views: list[View]) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Points observed by at least one registered view, with tracks as view indices."""
    index = {v.image_id: i for i, v in enumerate(views)}
    xyz, ids, tracks = [], [], []
    for pid, point in rec.points3D.items():
        track = [index[e.image_id] for e in point.track.elements if e.image_id in index]
        if track:
            xyz.append(point.xyz)
            ids.append(pid)
            tracks.append(np.unique(np.asarray(track, dtype=np.int64)))
    points = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    return points, np.asarray(ids, dtype=np.int64), tracks


def _attach_point_ids(views: list[View], point_ids: np.ndarray, tracks: list[np.ndarray]) -> None:
    if not tracks:
        return
    lengths = np.fromiter((len(t) for t in tracks), dtype=np.int64, count=len(tracks))
    owners = np.repeat(point_ids, lengths)
    flat = np.concatenate(tracks)
    order = np.argsort(flat, kind="stable")
    bounds = np.searchsorted(flat[order], np.arange(len(views) + 1))
    for i, view in enumerate(views):
        view.point_ids = owners[order[bounds[i] : bounds[i + 1]]]


def load_scene(
    project: Path,
    images: Path | None = None,
    out_dir: Path | None = None,
    check_images: bool = True,
    model: int | None = None,
) -> Scene:
    """Load a COLMAP project (any layout of the module docstring) as a pinhole ``Scene``.

    Non-pinhole cameras are undistorted with pycolmap into ``<out_dir>/undistorted/`` (default
    ``<project>/aacvp/undistorted``) on the first run and reused afterwards. With
    ``check_images`` every image file must exist and match its camera's size (header read only).
    Raises ``InputError`` (one sentence) for every problem a user can fix. ``model``: use
    ``sparse/<model>`` (default: see :func:`choose_model`).

    Convention: COLMAP pixels; ``View.K`` is for the full-resolution (undistorted) image.
    """
    paths = resolve_project(project, images, model)
    rec = read_reconstruction(paths.model_dir)
    regs = registered_images(rec)
    if not regs:
        raise InputError(
            f"The COLMAP model in {paths.model_dir} has no registered images (no image has a "
            "pose); run the mapper until images register."
        )
    _check_files(regs, paths.image_dir)
    model_dir, image_dir = paths.model_dir, paths.image_dir
    distorted = _needs_undistortion(rec, regs)
    if distorted:
        from aacvp_cli.scene.undistort import undistorted_model

        out_dir = Path(out_dir) if out_dir is not None else default_output_dir(paths.root)
        model_dir, image_dir = undistorted_model(
            paths.model_dir, paths.image_dir, out_dir, distorted, len(regs)
        )
        rec = read_reconstruction(model_dir)
        regs = registered_images(rec)
    views = _build_views(rec, regs, image_dir, check_images)
    points, point_ids, tracks = _build_points(rec, views)
    _attach_point_ids(views, point_ids, tracks)
    log.debug("loaded %d views and %d points from %s", len(views), len(points), model_dir)
    return Scene(views=views, points=points, point_ids=point_ids, tracks=tracks,
                 image_dir=image_dir.resolve(), model_dir=model_dir.resolve())


@contextlib.contextmanager
def quiet_pycolmap():
    """Silence pycolmap's per-image info logging while it works."""
    import pycolmap

    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = max(level, 1)
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = level
