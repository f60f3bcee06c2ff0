"""What the Python peer benchmarks share (benchmarks/*_vs_lerobot.py import it from their folder)."""

from __future__ import annotations

import logging
import os
from pathlib import Path


class WarningLog(logging.Handler):
    """Collects lerobot's warnings while a dataset opens: they say what lerobot thinks of our files."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.seen: list[str] = []
        logging.getLogger().addHandler(self)

    def emit(self, record):
        self.seen.append(record.getMessage())

    def done(self) -> list[str]:
        logging.getLogger().removeHandler(self)
        return self.seen


def default_bin() -> str:
    target = os.environ.get("CARGO_TARGET_DIR", str(Path.home() / ".cache/unimem/target"))
    return os.environ.get("BIN") or str(Path(target) / "release" / "unimem")
