"""``--model N`` and the choice of model when ``sparse/`` holds several, through CliRunner."""

from __future__ import annotations

import pytest

from aacvp_cli.io.views_json import read_views_json
from tests.cli.helpers import assert_input_error, run
from tests.colmap_projects import make_project, make_split_project, synthesize

CHOICE = ("sparse/ holds 2 models; using sparse/1, which has the most registered images (5; "
          "sparse/0: 2). Pass --model N to choose another.")


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    """sparse/0: 2 registered images, sparse/1: 5 (of one synthetic scene)."""
    return make_split_project(tmp_path_factory.mktemp("split"), sizes=(2, 5))


def _stderr(result) -> str:
    return " ".join(result.stderr.split())  # rich wraps long log lines


def test_views_take_the_model_with_most_images_and_say_so_once(split, tmp_path):
    result = run("views", split, "--out", tmp_path / "o", "--json")
    assert result.exit_code == 0, result.output
    assert _stderr(result).count(CHOICE) == 1
    views = read_views_json(tmp_path / "o" / "views.json")
    assert len(views.references) == 5
    assert views.meta["model_dir"] == str((split / "sparse" / "1").resolve())


def test_model_option_picks_sparse_n_silently(split, tmp_path):
    result = run("views", split, "--model", 0, "--out", tmp_path / "o", "--json")
    assert result.exit_code == 0, result.output
    assert "models; using" not in _stderr(result)
    views = read_views_json(tmp_path / "o" / "views.json")
    assert len(views.references) == 2
    assert views.meta["model_dir"] == str((split / "sparse" / "0").resolve())
    out = tmp_path / "mvs"
    result = run("export", "mvsnet", split, "--model", 0, "--out", out, "--run", tmp_path / "w")
    assert result.exit_code == 0, result.output
    assert len(list((out / "images").glob("*.jpg"))) == 2


def test_model_option_keeps_the_project_run_folder(split, tmp_path):
    assert_input_error(run("fuse", split, "--model", 0), f"No depth/ folder in {split / 'aacvp'}")
    assert_input_error(run("eval", "sparse", split, "--model", 0),
                       f"No run folder at {split / 'aacvp'}")


@pytest.mark.parametrize("command", [
    ["views"], ["depth", "--ref", "1"], ["reconstruct"], ["fuse"], ["adapt"],
    ["export", "mvsnet", "--out", "{tmp}/x"], ["export", "colmap", "--out", "{tmp}/x"],
    ["eval", "sparse"],
])
def test_missing_model_is_an_input_error_naming_the_models(split, tmp_path, command):
    args = [a.format(tmp=tmp_path) for a in command]
    head = args[:2] if args[0] in ("export", "eval") else args[:1]
    result = run(*head, split, *args[len(head):], "--model", 5)
    assert_input_error(result, f"--model 5: {split / 'sparse' / '5'} is not a COLMAP model "
                       "folder; its models are sparse/0, sparse/1.")


def test_single_model_project_says_nothing_about_models(tmp_path):
    make_project(tmp_path, rec=synthesize(num_views=3, num_points=50))
    result = run("views", tmp_path, "--json")
    assert result.exit_code == 0, result.output
    assert "models; using" not in _stderr(result) and "sparse/" not in _stderr(result)
