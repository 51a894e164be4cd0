"""The one-sample overfit check: the training recipe must fit one sample (runs in CI).

Fresh weights, one fixed synthetic sample (64 x 48, 3 views, 2 levels), 120 Adam steps: the
loss must fall to a small fraction of its start and the depth on that very sample must be
close. With the recipe of sessions 1-5 (1 % block tolerance of the coarse ground truth) the
same run stalls near a third of its first loss with AbsRel above 0.2 (``benchmarks/
bench_overfit.py``), so this test fails on a recipe that cannot fit.
"""

from __future__ import annotations

import torch

from aacvp_cli.training.overfit import overfit_one_sample


def test_recipe_fits_one_sample(tmp_path):
    torch.set_num_threads(2)
    result = overfit_one_sample(tmp_path / "cache", iterations=120, size=(64, 48))
    assert all(torch.isfinite(torch.tensor(result.losses)))
    assert min(result.losses[-10:]) < 0.1 * result.losses[0], result.summary()
    assert result.abs_rel < 0.08, result.summary()
    assert result.eval_abs_rel < 0.12, result.summary()
