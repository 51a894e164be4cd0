"""The depth stage's plan: per reference its sources, depth range and processed image grid.

Unlike ``scene.plan.plan_references`` a reference whose plan fails (no source view, no depth
range) does not stop the others: it is returned as a failure with its one-sentence reason.
The processed size and ``K`` go to the processed entry (``io.views_json.PROCESSED_KEY``) of
the image's ``views.json`` entry (the fusion stage reads them to interpret the depth maps).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from aacvp_cli.errors import InputError
from aacvp_cli.inference.images import auto_levels, processed_size
from aacvp_cli.io.views_json import ReferenceEntry, ViewsFile, read_views_json, write_views_json
from aacvp_cli.scene.model import Scene
from aacvp_cli.scene.plan import reference_entry, views_file
from aacvp_cli.scene.ranges import DEFAULT_MARGIN, estimate_depth_range, require_points
from aacvp_cli.scene.views import DEPTH_MIN_SOURCES, select_sources


@dataclass
class DepthPlan:
    """Planned references (scene order) and the failures, ``{image name: reason}``."""

    entries: list[ReferenceEntry]
    indices: list[int]
    failures: dict[str, str] = field(default_factory=dict)


def plan_depth(
    scene: Scene,
    refs: Sequence[int] | None = None,
    num_src: int = 4,
    max_size: int = 1600,
    depth_range: tuple[float, float] | None = None,
    margin: float = DEFAULT_MARGIN,
) -> DepthPlan:
    """Sources, range and processed grid of every reference in ``refs`` (indices; None: all).

    Raises ``InputError`` only for problems of the whole scene (no sparse points and no
    ``depth_range``, a bad override).
    """
    require_points(scene, depth_range)
    plan = DepthPlan([], [])
    for selection in select_sources(scene, num_src=num_src, refs=refs,
                                    min_sources=DEPTH_MIN_SOURCES):
        view = scene.views[selection.ref]
        if not selection.sources:
            plan.failures[view.name] = (
                f"Image {view.name} has no source view (the model has a single registered "
                "image); add overlapping images.")
            continue
        try:
            depth = estimate_depth_range(scene, selection.ref, selection.sources, margin=margin,
                                         override=depth_range)
        except InputError as exc:
            if depth_range is not None:
                raise
            plan.failures[view.name] = str(exc)
            continue
        entry = reference_entry(scene, selection, depth)
        entry.set_processed(processed_size(view, max_size))
        plan.entries.append(entry)
        plan.indices.append(selection.ref)
    return plan


def check_image_files(scene: Scene) -> dict[int, str]:
    """``{view index: reason}`` of images whose header cannot be read or whose size is not
    their camera's (read from the file header only).

    Loading the scene with ``check_images=False`` and checking here lets one bad image fail
    alone; when every image is bad the first reason is raised (e.g. a wrong ``--images``).
    """
    from aacvp_cli.io.images import check_size, image_size

    bad = {}
    for index, view in enumerate(scene.views):
        try:
            check_size(view.path, image_size(view.path), (view.width, view.height))
        except InputError as exc:
            bad[index] = str(exc)
    if bad and len(bad) == len(scene.views):
        raise InputError(next(iter(bad.values())))
    return bad


def resolve_levels(scene: Scene, levels: int | None, max_size: int) -> int:
    """``levels``, or auto: from the smallest processed short side among the views."""
    if levels is not None:
        if levels < 0:
            raise InputError(f"--levels must be 0 or more, not {levels}.")
        return int(levels)
    sides = [min(processed_size(v, max_size).width, processed_size(v, max_size).height)
             for v in scene.views]
    return auto_levels(min(sides))


def merge_views_json(path: Path, scene: Scene, entries: list[ReferenceEntry],
                     num_src: int) -> ViewsFile:
    """Write ``entries`` into the ``views.json`` at ``path``, keeping the other references.

    An unreadable or foreign file is replaced. References are kept in scene order.
    """
    fresh = views_file(scene, entries, num_src)
    if path.is_file():
        try:
            old = read_views_json(path)
        except InputError:
            old = None
        if old is not None:
            new_names = {e.name for e in entries}
            kept = {e.name: e for e in old.references if e.name not in new_names}
            kept.update({e.name: e for e in entries})
            order = {v.name: i for i, v in enumerate(scene.views)}
            fresh.references = sorted(kept.values(), key=lambda e: order.get(e.name, 1 << 30))
    write_views_json(path, fresh)
    return fresh
