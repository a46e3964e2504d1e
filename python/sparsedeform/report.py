"""JSON reports (crossval, bench, demo), written atomically."""

from __future__ import annotations

import json
from pathlib import Path

from .formats import atomic_write

__all__ = ["write_json"]


def write_json(path, data: dict) -> None:
    """``data`` as indented JSON (keys in insertion order), written atomically."""
    text = json.dumps(data, indent=2) + "\n"
    with atomic_write(path) as tmp:
        Path(tmp).write_text(text, encoding="utf-8")
