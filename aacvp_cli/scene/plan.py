"""Per-reference plan (sources + depth range) of a scene, as written to ``views.json``."""

from __future__ import annotations

from collections.abc import Sequence

from aacvp_cli.io.views_json import ReferenceEntry, SourceEntry, ViewsFile
from aacvp_cli.scene.model import Scene
from aacvp_cli.scene.ranges import DEFAULT_MARGIN, estimate_depth_range, require_points
from aacvp_cli.scene.views import DEPTH_MIN_SOURCES, SourceSelection, select_sources


def reference_entry(scene: Scene, selection: SourceSelection, depth) -> ReferenceEntry:
    """The ``views.json`` entry of one reference from its selection and ``DepthRange``."""
    view = scene.views[selection.ref]
    sources = [
        SourceEntry(scene.views[i].name, scene.views[i].image_id, score, shared)
        for i, score, shared in zip(selection.sources, selection.scores, selection.shared,
                                    strict=True)
    ]
    return ReferenceEntry(
        name=view.name, image_id=view.image_id, K=view.K.copy(), width=view.width,
        height=view.height, sources=sources, depth_range=depth.as_tuple(),
        depth_range_source=depth.source, fallback=selection.fallback,
    )


def plan_references(
    scene: Scene,
    num_src: int = 4,
    depth_range: tuple[float, float] | None = None,
    refs: Sequence[int] | None = None,
    margin: float = DEFAULT_MARGIN,
    min_sources: int | None = DEPTH_MIN_SOURCES,
) -> list[ReferenceEntry]:
    """Sources and depth range of every reference (or of ``refs``, indices into the views).

    ``min_sources``: unscored sources top a reference up to this many (the depth stage's
    rule by default; None fills all ``num_src``). ``depth_range`` overrides every range.
    Raises ``InputError`` when a range cannot be estimated (empty points3D without an
    override).
    """
    require_points(scene, depth_range)
    entries = []
    for selection in select_sources(scene, num_src=num_src, refs=refs,
                                    min_sources=min_sources):
        depth = estimate_depth_range(
            scene, selection.ref, selection.sources, margin=margin, override=depth_range
        )
        entries.append(reference_entry(scene, selection, depth))
    return entries


def views_file(scene: Scene, entries: list[ReferenceEntry], num_src: int) -> ViewsFile:
    """A :class:`ViewsFile` of ``entries`` with the scene's folders as metadata."""
    meta = {
        "model_dir": str(scene.model_dir),
        "image_dir": str(scene.image_dir),
        "num_src": int(num_src),
        "num_views": len(scene.views),
        "num_points": int(len(scene.points)),
    }
    return ViewsFile(references=entries, meta=meta)
