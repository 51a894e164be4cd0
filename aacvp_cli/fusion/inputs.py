"""What fusion reads: per image its depth grid (size, K), depth, confidence, mask and colours.

Besides the confidence and the mask, a pixel can lose its depth to the *texture floor*: where
the grey image varies less than ``min_texture`` grey levels (standard deviation over a
:data:`TEXTURE_WINDOW` square) the match is ambiguous and a network fills in a smooth guess that
neighbouring views, which guess alike, confirm (a black studio background then becomes a shell
of points around the object). For the photometric part of the consistency test
(:mod:`aacvp_cli.fusion.engine`) a view also carries its grey image, smoothed over 3 x 3 pixels.

The depth stage writes ``depth/<name>.pfm`` and ``confidence/<name>.pfm`` in the *processed*
grid recorded in ``views.json`` (its processed entry: width, height, ``K``, scale, read
through ``io.views_json``);
without that entry (or without a ``views.json``) a depth map is at the full image size with the
image's own ``K``. :class:`ViewCache` keeps the few most recently used views in memory.

Convention: COLMAP pixels; arrays are row 0 at the top; depth 0 means no depth.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from aacvp_cli.errors import InputError
from aacvp_cli.geometry.consistency import pad_depth
from aacvp_cli.io.images import read_image_rgb
from aacvp_cli.io.layout import VIEWS_JSON, OutputLayout
from aacvp_cli.io.pfm import read_pfm
from aacvp_cli.io.run_json import RunRecord
from aacvp_cli.io.views_json import ViewsFile
from aacvp_cli.scene.model import Scene
from aacvp_cli.scene.views import select_sources

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ViewInput:
    """Where one image's depth lives and the pinhole camera of its grid."""

    index: int  # into Scene.views
    name: str
    K: np.ndarray  # (3, 3) intrinsics of the depth grid
    cam_from_world: np.ndarray  # (4, 4)
    width: int  # of the depth grid
    height: int
    depth_path: Path
    confidence_path: Path
    image_path: Path
    image_size: tuple[int, int]  # (width, height) of the image file
    grid_source: str = VIEWS_JSON  # where the grid size comes from (for error messages)


def _grid(entry, view) -> tuple[np.ndarray, int, int, str]:
    """(K, width, height, source) of one view's depth grid (processed entry, else full size)."""
    try:
        grid = None if entry is None else entry.processed
    except ValueError as exc:
        raise InputError(
            f"views.json has a {exc} for {view.name}; rerun `aacvp depth` for it.") from None
    if grid is None:
        return view.K, view.width, view.height, "its camera (views.json has no processed grid)"
    return grid.K, grid.width, grid.height, VIEWS_JSON


def resolve_refs(scene: Scene, refs: list[str] | None) -> list[int]:
    """Indices into ``scene.views`` of image names or ids (all views for None).

    Unknown names raise ``InputError``; duplicates are dropped, the order is kept.
    """
    return list(range(len(scene.views))) if refs is None else scene.require_views(refs)


def plan_inputs(
    scene: Scene, layout: OutputLayout, views: ViewsFile | None, refs: list[str] | None = None
) -> tuple[list[ViewInput], list[ViewInput], list[str]]:
    """``(inputs, references, missing)``: every image with a depth map (usable as a
    neighbour), those of them to fuse as references (``refs``: names or ids; None: all), and
    the names of the wanted references without a depth map.
    """
    inputs = []
    for index, view in enumerate(scene.views):
        if not layout.depth(view.name).is_file():
            continue
        K, width, height, source = _grid(None if views is None else views.by_name(view.name),
                                         view)
        inputs.append(ViewInput(index, view.name, K, view.cam_from_world, width, height,
                                layout.depth(view.name), layout.confidence(view.name),
                                view.path, (view.width, view.height), source))
    by_index = {v.index: v for v in inputs}
    wanted = resolve_refs(scene, refs)
    references = [by_index[i] for i in wanted if i in by_index]
    missing = [scene.views[i].name for i in wanted if i not in by_index]
    return inputs, references, missing


def stale_depth_maps(layout: OutputLayout, inputs: list[ViewInput]) -> list[str]:
    """Names of ``inputs`` whose depth map the last depth run did not make with its settings.

    ``run.json`` records the config hash of the run (weights, size, levels, planes, ...) and,
    per finished reference, the hash it was made with; a map recorded with another hash, or
    not recorded at all, is stale. Without a readable ``run.json`` (maps from elsewhere)
    nothing is stale.
    """
    return RunRecord(layout.run_json, quiet=True).stale([v.name for v in inputs])


def fusion_neighbours(scene: Scene, inputs: list[ViewInput], references: list[ViewInput],
                      count: int) -> dict[int, list[int]]:
    """Per reference (index into ``scene.views``), its best ``count`` views among ``inputs``.

    Ranked by covisibility (:func:`aacvp_cli.scene.views.select_sources`).
    """
    have = {v.index for v in inputs}
    wanted = min(len(scene.views) - 1, count + len(scene.views) - len(have))
    selections = select_sources(scene, num_src=max(1, wanted),
                                refs=[v.index for v in references])
    return {s.ref: [i for i in s.sources if i in have][:count] for s in selections}


#: Side of the square over which the texture (grey standard deviation) is measured.
TEXTURE_WINDOW = 5


def grey_levels(rgb: np.ndarray) -> np.ndarray:
    """(H, W) float32 grey levels 0-255 of an (H, W, 3) uint8 RGB image."""
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)


def texture(grey: np.ndarray, window: int = TEXTURE_WINDOW) -> np.ndarray:
    """(H, W) float32 standard deviation of ``grey`` over a ``window`` square (grey levels)."""
    mean = cv2.blur(grey, (window, window), borderType=cv2.BORDER_REFLECT)
    square = cv2.blur(grey * grey, (window, window), borderType=cv2.BORDER_REFLECT)
    return np.sqrt(np.maximum(square - mean * mean, 0.0))


@dataclass
class LoadedView:
    """One view in memory: usable depth (0 where rejected) and colours in the depth grid.

    Attributes:
        view: its :class:`ViewInput`.
        depth: (H, W) float32 tensor; 0 where there is no depth, the confidence is below
            ``min_conf``, the texture below ``min_texture`` or the mask rejects the pixel.
        colors: (H, W, 3) uint8 tensor.
        padded: ``depth`` with a zero border, flattened (for the consistency lookups).
        packed: the colours in the same padded grid, one int64 a pixel (:func:`pack_colors`).
        grey: the grey levels (0-255) smoothed over 3 x 3 pixels, float32, in the same padded
            grid (border 0); None unless loaded for the photometric test.
        counts: pixels with a depth, then also passing the confidence, then also the texture
            floor, then also the mask.
        max_conf: the highest confidence of a pixel with a depth (for error messages).
    """

    view: ViewInput
    depth: torch.Tensor
    colors: torch.Tensor
    counts: tuple[int, int, int, int]
    max_conf: float
    padded: torch.Tensor | None = None
    packed: torch.Tensor | None = None
    grey: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if self.padded is None:
            self.padded = pad_depth(self.depth)
        if self.packed is None:
            self.packed = pack_colors(self.colors)


#: Bits per channel of :func:`pack_colors`: sums of up to 8000 colours cannot overflow.
CHANNEL_BITS = 21


def pack_colors(colors: torch.Tensor) -> torch.Tensor:
    """((H + 2) * (W + 2),) int64 ``r << 42 | g << 21 | b`` of (H, W, 3) uint8, zero border.

    Sums of packed values add the channels independently (21 bits each), so a weighted colour
    sum is one multiply-add per neighbour.
    """
    height, width = colors.shape[:2]
    weights = np.array([1 << (2 * CHANNEL_BITS), 1 << CHANNEL_BITS, 1], dtype=np.int64)
    out = np.zeros((height + 2, width + 2), dtype=np.int64)
    out[1:-1, 1:-1] = colors.cpu().numpy().astype(np.int64) @ weights
    return torch.from_numpy(out.reshape(-1)).to(colors.device)


def unpack_sums(sums: torch.Tensor) -> torch.Tensor:
    """(N, 3) int64 channel sums of (N,) sums of :func:`pack_colors` values."""
    mask = (1 << CHANNEL_BITS) - 1
    return torch.stack([(sums >> (2 * CHANNEL_BITS)) & mask, (sums >> CHANNEL_BITS) & mask,
                        sums & mask], dim=1)


def _read_map(path: Path, view: ViewInput, what: str, warned: set) -> np.ndarray:
    """A one-channel PFM of the view's grid size; NaN, inf and negatives become 0 (warned)."""
    data = read_pfm(path)
    if data.ndim != 2:
        raise InputError(f"{path} has 3 channels; a {what} map has one. Rerun `aacvp depth`.")
    if data.shape != (view.height, view.width):
        raise InputError(
            f"{path} is {data.shape[1]}x{data.shape[0]} but {view.grid_source} gives "
            f"{view.width}x{view.height} for {view.name}; rerun `aacvp depth` for it."
        )
    bad = ~np.isfinite(data) | (data < 0)
    count = int(bad.sum())
    if count and path not in warned:
        warned.add(path)
        nans = int(np.isnan(data).sum())
        log.warning("%s holds %d NaN/infinite or negative values (%d NaN); treated as no %s.",
                    path, count, nans, what)
    return np.where(bad, 0.0, data).astype(np.float32) if count else data


def read_mask(mask_dir: Path, view: ViewInput) -> np.ndarray | None:
    """(H, W) bool keep-mask of the view resized to its depth grid, or None without a file.

    Looks for ``<name>.png``, ``<name without suffix>.png`` and ``<name>`` (white = keep).
    """
    stem = Path(view.name).with_suffix("")
    for candidate in (f"{view.name}.png", f"{stem}.png", view.name):
        path = Path(mask_dir) / candidate
        if path.is_file():
            mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if mask is None:
                raise InputError(f"Cannot read the mask {path}; replace it with a PNG.")
            if mask.shape != (view.height, view.width):
                mask = cv2.resize(mask, (view.width, view.height),
                                  interpolation=cv2.INTER_NEAREST)
            return mask > 127
    return None


def load_view(view: ViewInput, min_conf: float, mask_dir: Path | None, device="cpu",
              warned: set | None = None, min_texture: float = 0.0,
              photometric: bool = False) -> LoadedView:
    """Read one view's depth, confidence, mask and image (resized to the depth grid).

    Pixels whose :func:`texture` is below ``min_texture`` grey levels lose their depth;
    ``photometric`` also keeps the smoothed grey image (``LoadedView.grey``).
    """
    warned = set() if warned is None else warned
    depth = _read_map(view.depth_path, view, "depth", warned)
    has_depth = depth > 0
    if view.confidence_path.is_file():
        conf = _read_map(view.confidence_path, view, "confidence", warned)
    else:
        conf = has_depth.astype(np.float32)
    keep = has_depth & (conf >= min_conf)
    counts = [int(has_depth.sum()), int(keep.sum())]
    rgb = read_image_rgb(view.image_path, expected_size=view.image_size)
    if rgb.shape[:2] != (view.height, view.width):
        rgb = cv2.resize(rgb, (view.width, view.height), interpolation=cv2.INTER_AREA)
    grey = grey_levels(rgb) if min_texture > 0 or photometric else None
    if min_texture > 0:
        keep &= texture(grey) >= min_texture
    counts.append(int(keep.sum()))
    if mask_dir is not None:
        mask = read_mask(mask_dir, view)
        if mask is not None:
            keep &= mask
        elif view.name not in warned:
            warned.add(view.name)
            log.warning("No mask for %s in %s; keeping all of its pixels.", view.name, mask_dir)
    counts.append(int(keep.sum()))
    max_conf = float(conf[has_depth].max()) if counts[0] else 0.0
    smoothed = None
    if photometric:
        smoothed = pad_depth(torch.from_numpy(
            cv2.blur(grey, (3, 3), borderType=cv2.BORDER_REFLECT)).to(device))
    return LoadedView(
        view=view,
        depth=torch.from_numpy(np.where(keep, depth, 0.0).astype(np.float32)).to(device),
        colors=torch.from_numpy(np.ascontiguousarray(rgb)).to(device),
        counts=(counts[0], counts[1], counts[2], counts[3]),
        max_conf=max_conf,
        grey=smoothed,
    )


class ViewCache:
    """Least-recently-used cache of :class:`LoadedView` (memory: ``capacity`` views)."""

    def __init__(self, views: list[ViewInput], capacity: int, min_conf: float,
                 mask_dir: Path | None, device="cpu", min_texture: float = 0.0,
                 photometric: bool = False) -> None:
        self.views = {v.index: v for v in views}
        self.capacity = max(1, capacity)
        self.min_conf, self.mask_dir, self.device = min_conf, mask_dir, device
        self.min_texture, self.photometric = min_texture, photometric
        self.loads = 0
        self.warned: set = set()
        self._items: OrderedDict[int, LoadedView] = OrderedDict()

    def get(self, index: int) -> LoadedView:
        """The loaded view of ``scene.views[index]`` (read from disk on a miss)."""
        if index in self._items:
            self._items.move_to_end(index)
            return self._items[index]
        item = load_view(self.views[index], self.min_conf, self.mask_dir, self.device,
                         self.warned, self.min_texture, self.photometric)
        self.loads += 1
        self._items[index] = item
        while len(self._items) > self.capacity:
            self._items.popitem(last=False)
        return item
