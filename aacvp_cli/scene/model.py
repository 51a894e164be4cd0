"""The in-memory scene every stage works on: pinhole views, sparse points and their tracks.

Convention: COLMAP pixels (origin at the image corner, pixel centres at ``u + 0.5``);
``cam_from_world`` maps world points to camera coordinates (x right, y down, z forward).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class View:
    """One registered image with a pinhole camera.

    Attributes:
        image_id: COLMAP image id.
        name: image file name relative to the image folder (may hold sub-folders).
        path: absolute path of the image file.
        K: (3, 3) float64 intrinsics of the full-resolution image.
        cam_from_world: (4, 4) float64 rigid transform.
        width, height: image size in pixels.
        point_ids: (n,) int64 ids of the sparse points this image observes (index into
            ``Scene.points`` rows via ``Scene.point_index``).
    """

    image_id: int
    name: str
    path: Path
    K: np.ndarray
    cam_from_world: np.ndarray
    width: int
    height: int
    point_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    @property
    def world_from_cam(self) -> np.ndarray:
        """(4, 4) inverse of ``cam_from_world``."""
        rot, trans = self.cam_from_world[:3, :3], self.cam_from_world[:3, 3]
        out = np.eye(4)
        out[:3, :3] = rot.T
        out[:3, 3] = -rot.T @ trans
        return out

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in world coordinates."""
        return self.world_from_cam[:3, 3]

    @property
    def viewing_direction(self) -> np.ndarray:
        """(3,) unit optical axis (camera +z) in world coordinates."""
        return self.cam_from_world[2, :3].copy()


@dataclass
class Scene:
    """A COLMAP model reduced to what dense stereo needs.

    Attributes:
        views: registered pinhole views, ordered by image id.
        points: (N, 3) float64 sparse point positions (world).
        point_ids: (N,) int64 COLMAP ids of those points.
        tracks: list of N int arrays; ``tracks[i]`` holds the indices into ``views`` of the
            images that observe point ``i``.
        image_dir: folder the image names are relative to.
        model_dir: folder of the (possibly undistorted) sparse model actually used.
    """

    views: list[View]
    points: np.ndarray
    point_ids: np.ndarray
    tracks: list[np.ndarray]
    image_dir: Path
    model_dir: Path

    def __post_init__(self) -> None:
        ids = np.asarray(self.point_ids, dtype=np.int64).ravel()
        self._order = np.argsort(ids, kind="stable")
        self._sorted_ids = ids[self._order]

    def point_index(self, ids: np.ndarray) -> np.ndarray:
        """Rows of ``points`` for COLMAP point ids (ids not in the model are dropped).

        Vectorised: a sorted lookup, no Python loop over the ids.
        """
        ids = np.asarray(ids, dtype=np.int64).ravel()
        if ids.size == 0 or self._sorted_ids.size == 0:
            return np.zeros(0, dtype=np.int64)
        pos = np.minimum(np.searchsorted(self._sorted_ids, ids), self._sorted_ids.size - 1)
        found = self._sorted_ids[pos] == ids
        return self._order[pos[found]].astype(np.int64)

    def view_index(self, ref: str | int) -> int:
        """Index into ``views`` of an image given by COLMAP id or file name; -1 if absent."""
        for i, view in enumerate(self.views):
            if str(view.image_id) == str(ref) or view.name == str(ref):
                return i
        return -1

    def require_views(self, refs) -> list[int]:
        """Indices of image ids or names (:meth:`require_view` each); duplicates go, the
        order stays."""
        return list(dict.fromkeys(self.require_view(ref) for ref in refs))

    def require_view(self, ref: str | int) -> int:
        """:meth:`view_index`, or ``InputError`` naming close image names when absent."""
        index = self.view_index(ref)
        if index >= 0:
            return index
        import difflib

        from aacvp_cli.errors import InputError

        close = difflib.get_close_matches(str(ref), [v.name for v in self.views], n=3,
                                          cutoff=0.5)
        hint = f"did you mean {', '.join(close)}?" if close else "run `aacvp views` to list them."
        raise InputError(f"The image '{ref}' is not a registered image of the model; {hint}")
