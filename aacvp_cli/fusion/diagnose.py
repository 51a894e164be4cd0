"""Counters of a fusion run, and the message that says why a result is empty.

The counters follow a pixel through the filters (depth, confidence, texture, mask,
consistency). For
the consistency test a bounded subsample of seeds keeps its per-neighbour errors, so that an
empty result can name the threshold that removed everything and suggest a value that keeps
points (found by re-running the test on the subsample with one threshold relaxed).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Rows of per-neighbour errors kept for the diagnosis (randomly thinned beyond this).
MAX_SAMPLES = 20000
#: A suggested value must keep at least this share of the sampled seeds.
MIN_SHARE = 0.02


@dataclass
class FusionStats:
    """Pixel counts through the filters, summed over the fused views."""

    pixels: int = 0
    with_depth: int = 0
    confident: int = 0
    textured: int = 0
    unmasked: int = 0
    seeds: int = 0
    points: int = 0
    max_agree: int = 0
    max_conf: float = 0.0
    samples: list = field(default_factory=list, repr=False)
    _rows: int = field(default=0, repr=False)

    def add_view(self, loaded) -> None:
        """Count a :class:`~aacvp_cli.fusion.inputs.LoadedView` (once, as a reference)."""
        self.pixels += loaded.view.width * loaded.view.height
        self.with_depth += loaded.counts[0]
        self.confident += loaded.counts[1]
        self.textured += loaded.counts[2]
        self.unmasked += loaded.counts[3]
        self.max_conf = max(self.max_conf, loaded.max_conf)

    def add_fused(self, fused) -> None:
        """Count a :class:`~aacvp_cli.fusion.engine.FusedPoints`."""
        self.seeds += fused.seeds
        self.points += len(fused.xyz)
        self.max_agree = max(self.max_agree, fused.max_agree)
        if fused.err2 is not None and fused.err2.shape[1]:
            self.samples.append((fused.err2, fused.rel))
            self._rows += len(fused.err2)
            if self._rows > 2 * MAX_SAMPLES:
                self._thin()

    def _thin(self) -> None:
        width = max(s[0].shape[1] for s in self.samples)
        err2, rel = _stack(self.samples, width)
        pick = np.random.default_rng(0).choice(len(err2), MAX_SAMPLES, replace=False)
        self.samples, self._rows = [(err2[pick], rel[pick])], MAX_SAMPLES

    def to_dict(self) -> dict:
        keys = ("pixels", "with_depth", "confident", "textured", "unmasked", "seeds", "points",
                "max_agree")
        return {k: int(getattr(self, k)) for k in keys}


def _stack(samples, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(S, width) arrays; references with fewer neighbours are padded with inf."""
    def pad(array):
        out = np.full((len(array), width), np.inf, np.float32)
        out[:, : array.shape[1]] = array
        return out

    return (np.concatenate([pad(s[0]) for s in samples]),
            np.concatenate([pad(s[1]) for s in samples]))


def _nice_ceil(value: float) -> float:
    """``value`` rounded up to two significant digits."""
    scale = 10.0 ** (np.floor(np.log10(value)) - 1)
    return float(np.ceil(value / scale - 1e-9) * scale)


def _needed(values: np.ndarray, other_ok: np.ndarray, min_views: int) -> np.ndarray:
    """Per row, the threshold on ``values`` that lets ``min_views`` neighbours pass (given
    the other test's result ``other_ok``); inf where fewer neighbours pass the other test."""
    candidates = np.where(other_ok, values, np.inf)
    return np.sort(candidates, axis=1)[:, min_views - 1]


def _relaxed(needed: np.ndarray, current: float):
    """``(value, share)``: a value above ``current`` keeping half the rows (or as many as can
    be kept), or None when too few rows can be kept by this threshold alone."""
    finite = np.isfinite(needed)
    if finite.mean() < MIN_SHARE:
        return None
    value = _nice_ceil(max(float(np.quantile(needed[finite], min(0.5, finite.mean()))),
                           current * 1.01))
    return value, float(np.mean(needed <= value))


def _suggestions(stats: FusionStats, reproj: float, depth_diff: float, min_views: int):
    """``[(option, value, share)]``: single relaxations that keep points, most useful first."""
    if not stats.samples:
        return []
    err2, rel = _stack(stats.samples, max(s[0].shape[1] for s in stats.samples))
    if min_views > err2.shape[1]:
        return []
    found = []
    reproj_ok, depth_ok = err2 < reproj * reproj, rel < depth_diff
    relaxed = _relaxed(np.sqrt(_needed(err2, depth_ok, min_views)), reproj)
    if relaxed is not None:
        found.append(("--max-reproj", *relaxed))
    relaxed = _relaxed(_needed(rel, reproj_ok, min_views), depth_diff)
    if relaxed is not None and relaxed[0] < 1:
        found.append(("--max-depth-diff", *relaxed))
    agree = (reproj_ok & depth_ok).sum(axis=1)
    for fewer in range(min_views - 1, 0, -1):
        if np.mean(agree >= fewer) >= MIN_SHARE:
            found.append(("--min-views", fewer, float(np.mean(agree >= fewer))))
            break
    return sorted(found, key=lambda item: -item[2])


def empty_message(stats: FusionStats, config, min_views: int) -> str:
    """One sentence: which filter removed every pixel, and what to try instead.

    ``config`` is the run's :class:`~aacvp_cli.config.FusionConfig`; ``min_views`` the value
    used (it may have been lowered for a small project).
    """
    min_conf, reproj, depth_diff = config.min_conf, config.max_reproj, config.max_depth_diff
    if stats.with_depth == 0:
        return ("The depth maps hold no depth (every pixel is 0 or NaN); rerun `aacvp depth` "
                "for these images.")
    if stats.confident == 0:
        suggest = float(f"{stats.max_conf * 0.5:.2g}")
        return (f"--min-conf {min_conf:g} removed every pixel (the highest confidence is "
                f"{stats.max_conf:.3g}); try --min-conf {suggest:g}.")
    if stats.textured == 0:
        return (f"--min-texture {config.min_texture:g} removed every pixel (the images vary "
                "less than that); try --min-texture 0.")
    if stats.unmasked == 0:
        return (f"The masks in --mask-dir {config.mask_dir} removed every pixel; masks keep their "
                "white pixels, check that they are not inverted.")
    if config.max_color_diff is not None:
        depth_diff_text = f"{depth_diff:g}, --max-color-diff {config.max_color_diff:g}"
    else:
        depth_diff_text = f"{depth_diff:g}"
    head = (f"No pixel passed the consistency check (--max-reproj {reproj:g}, --max-depth-diff "
            f"{depth_diff_text}, --min-views {min_views}; at most {stats.max_agree} neighbours "
            "agreed with one pixel)")
    found = _suggestions(stats, reproj, depth_diff, min_views)
    if not found:
        return (head + "; no single threshold explains it: check that the depth maps belong to "
                "these cameras (views.json) or rerun `aacvp depth`.")
    option = found[0][0]
    tries = " or ".join(f"{o} {v:g} (keeps {100 * s:.0f}% of the sampled pixels)"
                        for o, v, s in found)
    return f"{head}; {option} is the tightest: try {tries}."
