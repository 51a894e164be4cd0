"""views.json: round trip, keys added by later stages survive, malformed files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from aacvp_cli.errors import InputError
from aacvp_cli.io.views_json import (
    ReferenceEntry,
    SourceEntry,
    ViewsFile,
    read_views_json,
    write_views_json,
)


def entry(name="a.png", extra=None) -> ReferenceEntry:
    K = np.array([[100.0, 0, 32], [0, 101.0, 24], [0, 0, 1]])
    return ReferenceEntry(name=name, image_id=3, K=K, width=64, height=48,
                          sources=[SourceEntry("b.png", 4, 12.5, 30)], depth_range=(0.5, 2.0),
                          extra=extra or {})


def test_round_trip_keeps_extra_keys(tmp_path):
    views = ViewsFile([entry(extra={"processed_size": [32, 24]})], meta={"num_src": 4})
    write_views_json(tmp_path / "views.json", views)
    data = json.loads((tmp_path / "views.json").read_text())
    assert data["format"] == "aacvp-views" and data["num_src"] == 4
    assert data["references"][0]["processed_size"] == [32, 24]
    back = read_views_json(tmp_path / "views.json")
    ref = back.by_name("a.png")
    assert ref.extra == {"processed_size": [32, 24]} and ref.sources == views.references[0].sources
    np.testing.assert_allclose(ref.K, views.references[0].K)
    assert ref.depth_range == (0.5, 2.0) and back.by_name("zzz") is None
    assert back.meta["num_src"] == 4


def test_bad_files(tmp_path):
    with pytest.raises(InputError, match="run `aacvp views` first"):
        read_views_json(tmp_path / "views.json")
    (tmp_path / "views.json").write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        read_views_json(tmp_path / "views.json")
    (tmp_path / "views.json").write_text(json.dumps({"format": "aacvp-views",
                                                    "references": [{"name": "a"}]}))
    with pytest.raises(InputError, match="malformed reference"):
        read_views_json(tmp_path / "views.json")


def test_processed_grid_is_read_in_one_place_with_both_spellings():
    import numpy as np
    import pytest

    from aacvp_cli.io.views_json import ProcessedGrid, ReferenceEntry

    K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    entry = ReferenceEntry("a.png", 1, K, 64, 48, [], (1.0, 2.0))
    assert entry.processed is None
    grid = ProcessedGrid(32, 24, K * [[0.5], [0.5], [1]], 0.5)
    entry.set_processed(grid)
    again = ReferenceEntry.from_dict(entry.to_dict()).processed
    assert (again.width, again.height, again.scale) == (32, 24, 0.5)
    assert np.allclose(again.K, grid.K)
    entry.extra["processed"] = {"size": [32, 24]}  # older spelling, no K: a pure resize
    assert np.allclose(entry.processed.K, grid.K) and entry.processed.scale == 0.5
    for broken in ({"width": 32}, {"width": "x", "height": 2}, {"size": [0, 24]}, [1, 2]):
        entry.extra["processed"] = broken
        with pytest.raises(ValueError, match="processed"):
            entry.processed  # noqa: B018
