"""Undistort a COLMAP model once with pycolmap and reuse the result on later runs.

``<out>/undistorted/`` holds what COLMAP's image undistorter writes (``images/``, ``sparse/``)
plus ``aacvp_source.json``, a fingerprint of the model and image folder it came from. The folder
is built under a temporary name and renamed when complete, so an interrupted run leaves nothing
half-made that a later run would trust.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
from pathlib import Path

from aacvp_cli.errors import AacvpError, InputError
from aacvp_cli.io.atomic import atomic_write_text
from aacvp_cli.io.layout import OutputLayout
from aacvp_cli.scene.colmap import quiet_pycolmap

log = logging.getLogger(__name__)

SOURCE_FILE = "aacvp_source.json"


def model_sha256(model_dir: Path) -> str:
    """sha256 of a model folder's files (``.bin`` and ``.txt``, names included)."""
    digest = hashlib.sha256()
    for path in sorted(Path(model_dir).iterdir()):
        if path.is_file() and path.suffix in (".bin", ".txt"):
            digest.update(path.name.encode())
            with open(path, "rb") as handle:
                for block in iter(lambda h=handle: h.read(1 << 20), b""):
                    digest.update(block)
    return digest.hexdigest()


def model_fingerprint(model_dir: Path, image_dir: Path) -> dict:
    """sha256 of the model files plus the resolved image folder: what the undistortion used."""
    return {"model_sha256": model_sha256(model_dir), "image_dir": str(Path(image_dir).resolve())}


def _reusable(target: Path, fingerprint: dict) -> bool:
    try:
        stored = json.loads((target / SOURCE_FILE).read_text())
    except (OSError, ValueError):
        return False
    return stored == fingerprint and (target / "sparse").is_dir() and (target / "images").is_dir()


def _run_undistorter(model_dir: Path, image_dir: Path, tmp: Path) -> None:
    import pycolmap

    with quiet_pycolmap():
        try:
            pycolmap.undistort_images(str(tmp), str(model_dir), str(image_dir),
                                      output_type="COLMAP")
        except Exception as exc:
            raise AacvpError(
                f"pycolmap could not undistort the images of {model_dir} ({exc}); check the "
                "camera parameters or undistort the project with COLMAP first."
            ) from exc


def undistorted_model(
    model_dir: Path, image_dir: Path, out_dir: Path, camera_models: list[str], num_images: int
) -> tuple[Path, Path]:
    """``(model_dir, image_dir)`` of the undistorted copy, made now or reused from before."""
    target = OutputLayout(Path(out_dir)).undistorted_dir
    fingerprint = model_fingerprint(model_dir, image_dir)
    if _reusable(target, fingerprint):
        log.info("Using the undistorted images already in %s.", target)
        return target / "sparse", target / "images"
    log.info(
        "Undistorting %d images (camera model %s) into %s; later runs reuse them.",
        num_images, ", ".join(camera_models), target,
    )
    tmp = target.with_name(target.name + ".partial")
    try:
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(
            f"Cannot write the undistorted images into {target.parent}: "
            f"{exc.strerror or exc}; pass --run DIR with a writable folder."
        ) from exc
    _run_undistorter(model_dir, image_dir, tmp)
    if not (tmp / "sparse").is_dir():
        raise AacvpError(f"pycolmap wrote no undistorted model for {model_dir}.")
    atomic_write_text(tmp / SOURCE_FILE, json.dumps(fingerprint, indent=2) + "\n")
    if target.exists():
        shutil.rmtree(target)
    tmp.rename(target)
    return target / "sparse", target / "images"
