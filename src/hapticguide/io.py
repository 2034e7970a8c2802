"""Writes a crash cannot leave half done: write a sibling temp file, then rename it.

Every output of the pipeline (Parquet shards, checkpoints, JSON reports, MCAP files) goes
through :func:`atomic_path`, so a stage killed mid-write leaves the previous file (or
none), never a truncated one that a later stage or DVC would take for a result.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


@contextmanager
def atomic_path(path: Path | str) -> Iterator[Path]:
    """A temporary sibling of ``path`` to write; renamed over ``path`` when the block
    succeeds, removed when it raises. The parent folder is created."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        yield tmp
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)


def atomic_write_text(path: Path | str, text: str) -> None:
    """``path`` holds either its old content or ``text``, never a part of it."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def atomic_write_json(obj: Any, path: Path | str) -> None:
    """``obj`` as indented JSON (keys in insertion order), written atomically."""
    atomic_write_text(path, json.dumps(obj, indent=2) + "\n")
