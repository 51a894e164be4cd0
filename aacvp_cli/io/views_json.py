"""``views.json``: per reference image its sources, depth range, intrinsics and image size.

Written by ``aacvp views`` and read by the depth and fusion stages. Keys a later stage adds to a
reference (e.g. the processed size and ``K``) are kept in :attr:`ReferenceEntry.extra` and
survive a read/write round trip; top-level keys other than ``references`` live in
:attr:`ViewsFile.meta`.

Convention: COLMAP pixels; ``K`` is for the full ``width x height`` image.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from aacvp_cli.errors import InputError
from aacvp_cli.io.atomic import atomic_write_text

FORMAT = "aacvp-views"
VERSION = 1

#: The ``extra`` key of the depth stage's image grid (``{width, height, K, scale}``).
PROCESSED_KEY = "processed"


@dataclass(frozen=True)
class ProcessedGrid:
    """The image grid the depth stage works in: ``width x height`` and its intrinsics ``K``.

    ``scale`` is ``width / original width`` (the vertical scale differs from it only by the
    rounding of ``height``; ``K`` holds both exactly). Stored under ``processed``.
    Convention: COLMAP pixels (``K[:2]`` scaled by ``(w / W, h / H)``).
    """

    width: int
    height: int
    K: np.ndarray
    scale: float

    def to_dict(self) -> dict[str, Any]:
        return {"width": int(self.width), "height": int(self.height),
                "K": np.asarray(self.K, dtype=np.float64).tolist(), "scale": float(self.scale)}

    @classmethod
    def from_dict(cls, data: Any, K: np.ndarray, size: tuple[int, int]) -> ProcessedGrid:
        """Parse a ``processed`` entry of an image with full-size ``K`` and ``size`` (W, H).

        Also reads the older spelling ``"size": [w, h]``; a grid without ``K`` is a pure
        resize of the full image. Raises ``ValueError`` when the entry is malformed.
        """
        try:
            if "size" in data:
                width, height = (int(v) for v in data["size"])
            else:
                width, height = int(data["width"]), int(data["height"])
            if "K" in data:
                grid_K = np.asarray(data["K"], dtype=np.float64).reshape(3, 3)
            else:
                grid_K = np.asarray(K, dtype=np.float64).copy()
                grid_K[0] *= width / size[0]
                grid_K[1] *= height / size[1]
            scale = float(data.get("scale", width / size[0]))
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ValueError(f"malformed '{PROCESSED_KEY}' entry ({exc!r})") from None
        if width < 1 or height < 1:
            raise ValueError(f"'{PROCESSED_KEY}' grid of {width}x{height} pixels")
        return cls(width, height, grid_K, scale)


@dataclass
class SourceEntry:
    """One source view of a reference."""

    name: str
    image_id: int
    score: float
    shared: int


@dataclass
class ReferenceEntry:
    """One reference image.

    Attributes:
        name: image name (relative to the image folder).
        image_id: COLMAP image id.
        K: (3, 3) float64 intrinsics of the full-resolution image.
        width, height: full-resolution image size.
        sources: source views, best first.
        depth_range: ``(dmin, dmax)``.
        depth_range_source: ``reference``, ``sources``, ``model`` or ``override``.
        fallback: True when some sources came from the camera-position fallback.
        extra: keys other stages added (kept as they are).
    """

    name: str
    image_id: int
    K: np.ndarray
    width: int
    height: int
    sources: list[SourceEntry]
    depth_range: tuple[float, float]
    depth_range_source: str = "reference"
    fallback: bool = False
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def processed(self) -> ProcessedGrid | None:
        """The depth stage's grid of this image (None before the depth stage planned it);
        ``ValueError`` when the entry is malformed."""
        data = self.extra.get(PROCESSED_KEY)
        if data is None:
            return None
        return ProcessedGrid.from_dict(data, self.K, (self.width, self.height))

    def set_processed(self, grid: ProcessedGrid) -> None:
        self.extra[PROCESSED_KEY] = grid.to_dict()

    def to_dict(self) -> dict[str, Any]:
        out = {
            "name": self.name,
            "image_id": int(self.image_id),
            "width": int(self.width),
            "height": int(self.height),
            "K": np.asarray(self.K, dtype=np.float64).tolist(),
            "depth_range": [float(self.depth_range[0]), float(self.depth_range[1])],
            "depth_range_source": self.depth_range_source,
            "fallback": bool(self.fallback),
            "sources": [
                {"name": s.name, "image_id": int(s.image_id), "score": round(float(s.score), 6),
                 "shared": int(s.shared)}
                for s in self.sources
            ],
        }
        out.update(self.extra)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ReferenceEntry:
        known = {"name", "image_id", "width", "height", "K", "depth_range",
                 "depth_range_source", "fallback", "sources"}
        return cls(
            name=str(data["name"]),
            image_id=int(data["image_id"]),
            K=np.asarray(data["K"], dtype=np.float64).reshape(3, 3),
            width=int(data["width"]),
            height=int(data["height"]),
            sources=[SourceEntry(str(s["name"]), int(s["image_id"]), float(s["score"]),
                                 int(s["shared"])) for s in data["sources"]],
            depth_range=(float(data["depth_range"][0]), float(data["depth_range"][1])),
            depth_range_source=str(data.get("depth_range_source", "reference")),
            fallback=bool(data.get("fallback", False)),
            extra={k: v for k, v in data.items() if k not in known},
        )


@dataclass
class ViewsFile:
    """The content of a ``views.json``."""

    references: list[ReferenceEntry]
    meta: dict[str, Any] = field(default_factory=dict)

    def by_name(self, name: str) -> ReferenceEntry | None:
        """The reference called ``name``, or None."""
        return next((r for r in self.references if r.name == name), None)

    def to_dict(self) -> dict[str, Any]:
        head = {"format": FORMAT, "version": VERSION}
        head.update({k: v for k, v in self.meta.items() if k not in ("format", "version")})
        head["references"] = [r.to_dict() for r in self.references]
        return head


def keep_extra(entries: list[ReferenceEntry], previous: ViewsFile | None) -> None:
    """Copy into ``entries`` the ``extra`` data of the same images in ``previous`` (in place).

    Used when ``views.json`` is rewritten with fresh sources and ranges, so that what later
    stages added survives. ``extra[PROCESSED_KEY]`` is kept only while it is still valid: the
    image's full size and ``K`` are those it was derived from; otherwise it is dropped and the
    depth stage computes it again. Keys already in a fresh entry's ``extra`` win.
    """
    if previous is None:
        return
    old = {ref.name: ref for ref in previous.references}
    for entry in entries:
        before = old.get(entry.name)
        if before is None:
            continue
        extra = dict(before.extra)
        same_image = (
            (before.width, before.height) == (entry.width, entry.height)
            and np.allclose(before.K, entry.K, rtol=1e-9, atol=1e-9)
        )
        if not same_image:
            extra.pop(PROCESSED_KEY, None)
        entry.extra = {**extra, **entry.extra}


def views_to_json(views: ViewsFile) -> str:
    """The JSON text of ``views`` (indented, newline-terminated)."""
    return json.dumps(views.to_dict(), indent=2) + "\n"


def write_views_json(path: str | os.PathLike, views: ViewsFile) -> None:
    """Write ``views`` to ``path`` atomically."""
    atomic_write_text(path, views_to_json(views))


def read_views_json(path: str | os.PathLike) -> ViewsFile:
    """Read a ``views.json``; ``InputError`` when it is missing or malformed."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise InputError(
            f"Cannot read {path} ({exc.strerror or exc}); run `aacvp views` first."
        ) from exc
    except ValueError as exc:
        raise InputError(f"{path} is not valid JSON ({exc}); rerun `aacvp views`.") from exc
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise InputError(f"{path} is not an aacvp views.json; rerun `aacvp views`.")
    try:
        refs = [ReferenceEntry.from_dict(r) for r in data["references"]]
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise InputError(f"{path} has a malformed reference ({exc!r}); rerun `aacvp views`.") \
            from exc
    meta = {k: v for k, v in data.items() if k != "references"}
    return ViewsFile(references=refs, meta=meta)
