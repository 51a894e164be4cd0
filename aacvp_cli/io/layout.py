"""Every output path of a run, in one place.

Default output root: ``<project>/aacvp/``. Image names keep their sub-folders
(``cam1/0001.jpg`` -> ``depth/cam1/0001.jpg.pfm``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

#: File names of the run folder's two records (their formats: io/run_json.py, io/views_json.py).
RUN_JSON = "run.json"
VIEWS_JSON = "views.json"


@dataclass(frozen=True)
class OutputLayout:
    """Paths of one output folder."""

    root: Path

    @property
    def run_json(self) -> Path:
        return self.root / RUN_JSON

    @property
    def views_json(self) -> Path:
        return self.root / VIEWS_JSON

    @property
    def undistorted_dir(self) -> Path:
        return self.root / "undistorted"

    @property
    def refined_dir(self) -> Path:
        """The bundle-adjusted model the run may use (``sparse/0``, its record ``refine.json``;
        ``scene/refine.py``)."""
        return self.root / "poses"

    @property
    def depth_dir(self) -> Path:
        return self.root / "depth"

    @property
    def cloud(self) -> Path:
        return self.root / "scene.ply"

    def depth(self, name: str) -> Path:
        return self.depth_dir / f"{name}.pfm"

    def confidence(self, name: str) -> Path:
        return self.root / "confidence" / f"{name}.pfm"

    def preview(self, name: str) -> Path:
        return self.root / "preview" / f"{name}.png"

    def mask(self, name: str) -> Path:
        return self.root / "masks" / f"{name}.png"

    @property
    def filtered_dir(self) -> Path:
        return self.root / "filtered"

    def filtered_depth(self, name: str) -> Path:
        return self.filtered_dir / f"{name}.pfm"

    @property
    def adapted_weights(self) -> Path:
        """``aacvp adapt``'s weights, written only when they validated better."""
        return self.root / "adapted.pt"

    @property
    def previous_weights(self) -> Path:
        """An earlier adaptation's ``adapted.pt``, set aside when a new one starts here."""
        return self.root / "adapted_previous.pt"

    @property
    def rejected_weights(self) -> Path:
        """Adapted weights that won at the training resolution but lost adapt's depth check."""
        return self.root / "adapted_rejected.pt"

    @property
    def adapt_record(self) -> Path:
        """What ``aacvp adapt`` did (``training.adapt.AdaptResult`` as JSON)."""
        return self.root / "adapt.json"

    @property
    def adapt_state(self) -> Path:
        """The resumable state of an adaptation (``aacvp adapt --resume``)."""
        return self.root / "adapt_state.pt"

    def adapt_check(self, weights: str) -> Path:
        """The run folder of adapt's depth-resolution check with ``weights`` (``before`` /
        ``after``)."""
        return self.root / "adapt_check" / weights

    def normal(self, name: str) -> Path:
        return self.root / "normal" / f"{name}.pfm"


def default_output_dir(project: Path) -> Path:
    """``<project>/aacvp``."""
    return Path(project) / "aacvp"
