"""The .vis visibility file (COLMAP's fused.ply.vis layout): bytes, streaming, merging."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from aacvp_cli.io.vis import (
    VisWriter,
    merge_visibility,
    pad_rows,
    read_vis,
    vis_path,
    write_vis,
)


def test_bytes_are_colmaps_layout(tmp_path):
    path = tmp_path / "scene.ply.vis"
    write_vis(path, [np.array([3, 0]), np.array([], np.int64), np.array([7])])
    expected = struct.pack("<Q", 3) + struct.pack("<5I", 2, 3, 0, 0, 1) + struct.pack("<I", 7)
    assert path.read_bytes() == expected
    assert [r.tolist() for r in read_vis(path)] == [[3, 0], [], [7]]
    assert vis_path(tmp_path / "scene.ply") == path


def test_streamed_chunks_of_different_widths_read_back_in_order(tmp_path):
    path = tmp_path / "a.vis"
    writer = VisWriter(path)
    writer.write(np.array([[1, -1, 4], [2, 5, -1]]))
    writer.write(np.array([[0], [9]]))
    assert not path.exists(), "nothing appears before close"
    assert writer.close() == 4
    assert [r.tolist() for r in read_vis(path)] == [[1, 4], [2, 5], [0], [9]]


def test_abort_leaves_no_file_and_damage_is_a_value_error(tmp_path):
    writer = VisWriter(tmp_path / "b.vis")
    writer.write(np.array([[1, 2]]))
    writer.abort()
    assert not list(tmp_path.iterdir())
    path = tmp_path / "c.vis"
    write_vis(path, [np.array([1, 2]), np.array([3])])
    data = path.read_bytes()
    for broken in (data[:4], data[:-4], data + b"\0\0\0\0"):
        path.write_bytes(broken)
        with pytest.raises(ValueError):
            read_vis(path)


def test_merge_is_the_union_of_each_groups_images():
    visibility = pad_rows([np.array([2, 0]), np.array([0, 5]), np.array([1]), np.array([3])])
    merged = merge_visibility(np.array([0, 0, 2, 1]), visibility, 3)
    rows = [sorted(int(i) for i in row if i >= 0) for row in merged]
    assert rows == [[0, 2, 5], [3], [1]]
