"""Fixtures shared by several test packages (``tests/cli``, ``tests/inference``, ``tests/fusion``).

Heavy imports (torch, the network, the synthetic fusion scenes) happen inside the fixtures, so
test modules that use none of them do not pay for them. Module-scoped fixtures are built once
per test module, as they were when each module defined its own copy. A module may still define
its own fixture of the same name (``tests/cli/test_views_cli.py`` has its own ``project``).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

SAMPLE_ROOM = Path(__file__).parents[1] / "sample_data" / "synthetic_room"


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> Path:
    """A random-init checkpoint of our format (torch limited to one thread)."""
    import torch

    from tests.inference.helpers import random_checkpoint

    torch.set_num_threads(1)
    return random_checkpoint(tmp_path_factory.mktemp("weights") / "random.pt")


@pytest.fixture
def project(tmp_path) -> Path:
    """A private copy of ``sample_data/synthetic_room`` without its ground-truth depth."""
    target = tmp_path / "room"
    shutil.copytree(SAMPLE_ROOM, target, ignore=shutil.ignore_patterns("gt_depth"))
    return target


@pytest.fixture(scope="module")
def gt(tmp_path_factory):
    """A synthetic project with exact depth maps (``tests.fusion.scenes.gt_run``, 6 views)."""
    from tests.fusion.scenes import gt_run

    return gt_run(tmp_path_factory.mktemp("gt"), seed=3, num_views=6)
