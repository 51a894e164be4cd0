"""``run.json``, the record of a run: one owner for reading and writing it.

It holds the depth stage's resolved configuration, versions, the weights' sha256 and a hash of
everything that changes the depth maps (``config_hash``); every finished reference is listed
under ``references`` with the hash it was computed with, failures under ``failures``. Fusion
adds a ``fusion`` section (only to a record the depth stage started). Keys other stages add
are kept on every rewrite, which is atomic.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from aacvp_cli.io.atomic import atomic_write_text

log = logging.getLogger(__name__)

RUN_FORMAT = "aacvp-run"
RUN_VERSION = 1


class RunRecord:
    """The content of ``run.json``, read once and rewritten atomically after every change.

    ``quiet``: an unreadable or foreign file reads as empty without a warning (for readers
    that only look, such as fusion's staleness check).
    """

    def __init__(self, path: Path, quiet: bool = False):
        self.path = Path(path)
        self.quiet = quiet
        self.data = self._read()

    def _read(self) -> dict[str, Any]:
        if not self.path.is_file():
            return {}
        try:
            data = json.loads(self.path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            if not self.quiet:
                log.warning("Ignoring the unreadable %s (%s); every reference is redone.",
                            self.path, exc)
            return {}
        if not isinstance(data, dict) or data.get("format") != RUN_FORMAT:
            if not self.quiet:
                log.warning("Ignoring %s: it is not an aacvp run record.", self.path)
            return {}
        return data

    @property
    def exists(self) -> bool:
        """Whether the depth stage started this record (a readable aacvp run.json)."""
        return bool(self.data)

    @property
    def references(self) -> dict[str, dict]:
        refs = self.data.get("references")
        return refs if isinstance(refs, dict) else {}

    @property
    def config_hash(self) -> str | None:
        value = self.data.get("config_hash")
        return value if isinstance(value, str) else None

    def finished_with(self, name: str, digest: str) -> bool:
        """Whether ``name`` was finished with the configuration hash ``digest``."""
        entry = self.references.get(name)
        return isinstance(entry, dict) and entry.get("config_hash") == digest

    def stale(self, names: list[str]) -> list[str]:
        """The ``names`` not finished with the record's current hash (none without a record)."""
        current = self.config_hash
        if current is None:
            return []
        return [name for name in names if not self.finished_with(name, current)]

    def start(self, header: dict[str, Any]) -> None:
        """Set the run's header (config, versions, weights, hash); keep earlier references."""
        references = self.references
        self.data.update(header)
        self.data.update({"format": RUN_FORMAT, "version": RUN_VERSION,
                          "references": references})
        self.data.setdefault("failures", {})
        self.save()

    def finish_reference(self, name: str, info: dict[str, Any]) -> None:
        self.data.setdefault("references", {})[name] = info
        self.data.setdefault("failures", {}).pop(name, None)
        self.save()

    def fail_reference(self, name: str, message: str) -> None:
        self.data.setdefault("references", {}).pop(name, None)
        self.data.setdefault("failures", {})[name] = message
        self.save()

    def set(self, key: str, value: Any) -> None:
        self.data[key] = value
        self.save()

    def save(self) -> None:
        atomic_write_text(self.path, json.dumps(self.data, indent=2, default=str) + "\n")
