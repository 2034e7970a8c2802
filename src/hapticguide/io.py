"""File I/O every layer shares: atomic writes, stale-output cleanup, Parquet list columns.

**Atomic writes.** A crash cannot leave a write half done: write a sibling temp file,
then rename it.

Every output of the pipeline (Parquet shards, checkpoints, JSON reports, MCAP files) goes
through :func:`atomic_path`, so a stage killed mid-write leaves the previous file (or
none), never a truncated one that a later stage or DVC would take for a result.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq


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


def remove_stale(folder: Path | str, patterns: Iterable[str],
                 keep: Iterable[Path | str] = ()) -> list[Path]:
    """Delete the files under ``folder`` that match a glob of ``patterns`` and are not in
    ``keep``; returns them, sorted.

    Every stage removes the outputs of an earlier run that it does not write this time (a
    fold, seed, method or session that is gone) and temporaries a killed run left, so an
    output folder always holds exactly one run's files and DVC hashes nothing stale.
    """
    kept = {Path(k) for k in keep}
    stale = sorted({f for p in patterns for f in Path(folder).glob(p) if f not in kept})
    for f in stale:
        f.unlink()
    return stale


def latents_path(latents_dir: Path | str, protocol: str, fold: int) -> Path:
    """``<latents_dir>/<protocol>/fold-<fold>.parquet``: one fold's depth latents, written by
    the ``latents`` stage and read by training, the ridge and adaptation."""
    return Path(latents_dir) / protocol / f"fold-{fold}.parquet"


def fixed_list(values: np.ndarray, dtype: pa.DataType,
                valid: np.ndarray | None = None) -> pa.Array:
    """``(n, ...)`` array -> fixed-size list array of the flattened rows, nulls where not valid.

    Built from buffers (validity bitmap) so it works on every pyarrow >= 15.
    """
    n = values.shape[0]
    size = int(np.prod(values.shape[1:]))
    child = pa.array(np.ascontiguousarray(values).reshape(-1), dtype)
    buffers: list[pa.Buffer | None] = [None]
    if valid is not None and not valid.all():
        buffers = [pa.py_buffer(np.packbits(valid.astype(bool), bitorder="little"))]
    return pa.Array.from_buffers(pa.list_(dtype, size), n, buffers, children=[child])


def list_column(table: pa.Table, name: str, shape: tuple[int, ...],
                fill: float | int = np.nan) -> tuple[np.ndarray, np.ndarray]:
    """A fixed-size list column as an array ``(n, *shape)`` and its row-valid mask.

    Null rows are set to ``fill`` (NaN for floats; pass an int such as -1 for int64 stamps,
    which are converted exactly, never through float).
    """
    col = table[name]
    arr = col.combine_chunks() if col.num_chunks != 1 else col.chunk(0)
    n = len(arr)
    size = int(np.prod(shape))
    if arr.type.list_size != size:
        raise ValueError(f"column {name} holds {arr.type.list_size} values per row, "
                         f"expected {size} for shape {shape}")
    valid = arr.is_valid().to_numpy(zero_copy_only=False)
    child = arr.values.slice(arr.offset * size, n * size)  # .values ignores the offset
    if child.null_count:
        child = pc.fill_null(child, 0)
    out = child.to_numpy(zero_copy_only=False).reshape(n, *shape).copy()
    if not valid.all():
        out[~valid] = fill
    return out, valid


def load_latents(path: Path | str) -> tuple[np.ndarray, pa.Table]:
    """``(z (N, latent_dim) float32, keys table)`` of a latents file."""
    table = pq.read_table(path)
    dim = table.schema.field("z").type.list_size
    z = list_column(table, "z", (dim,))[0]
    return z, table.drop_columns(["z"])
