"""The one-sample overfit check: the training recipe must fit one sample (runs in CI).

Fresh weights, one fixed synthetic sample (48 x 32, 3 views, 2 levels), 120 Adam steps: the
loss must fall to a small fraction of its start and the depth on that very sample must be
close. With the recipe of sessions 1-5 (1 % block tolerance of the coarse ground truth,
range units, linear planes, shared norms) the same run stalls above a tenth of its first loss
with AbsRel 0.18 (``benchmarks/bench_overfit.py --iterations 120 --size 48x32``,
``benchmarks/results_overfit.md``, session 17), so this test fails on a recipe that cannot
fit. 48 x 32 keeps it under a minute on two AVX2 cores in fp32 (64 x 48 took 69 s in CI); at
fewer iterations the eval-mode BatchNorm statistics have not settled on the shipped recipe.
It trains in fp32 on every CPU, so that it judges the recipe and not a CPU's bf16 kernels: on
the avx512_bf16 EPYC of session 25 bf16 runs were not reproducible and one in five stalled
(loss 19.6 -> 4.15), which session 26 traced to oneDNN's wrong bf16 weight gradient on
depth-2 volumes (now repaired by ``guarded_conv3d``: 19.638 -> 0.338 in four bf16 runs of
four); fp32 gives the same losses every run (0.339).
"""

from __future__ import annotations

import torch

from aacvp_cli.training.overfit import overfit_one_sample


def test_recipe_fits_one_sample(tmp_path):
    torch.set_num_threads(2)
    result = overfit_one_sample(tmp_path / "cache", iterations=120, size=(48, 32),
                                precision="fp32")
    assert all(torch.isfinite(torch.tensor(result.losses)))
    assert min(result.losses[-10:]) < 0.1 * result.losses[0], result.summary()
    assert result.abs_rel < 0.08, result.summary()
    assert result.eval_abs_rel < 0.12, result.summary()
