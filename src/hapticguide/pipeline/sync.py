"""The ``sync`` stage: every raw session -> one Parquet table on the 4 Hz tick grid.

Each file goes through :func:`hapticguide.data.ingest.sync.sync_file` (in
``ingest.workers`` processes), which writes ``<out_dir>/<participant>/<session>.parquet``.

Every input file is accounted for in ``reports/sync.json`` with a status:

* ``ok``: read completely, nothing lost;
* ``salvaged``: usable, but something was lost and is reported (a truncated file whose
  complete chunks were used, a corrupt chunk skipped, non-finite samples dropped);
* ``skipped``: nothing written, with the reason (missing topic, unsupported type or
  encoding, not an MCAP file, empty or too short).

With ``ingest.on_error: fail`` the first skipped file stops the stage after the report is
written; with ``skip`` the stage goes on. The report's counts reconcile:
files = ok + salvaged + skipped.
"""

from __future__ import annotations

import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from tqdm import tqdm

from hapticguide.config import IngestParams
from hapticguide.data.ingest.sync import claim_outputs, sync_file
from hapticguide.io import atomic_write_text, remove_stale


class SyncError(RuntimeError):
    """Raised with ``on_error: fail``; the report is already written."""


def _clean(out_dir: Path) -> None:
    remove_stale(out_dir, ["*/*.parquet", "*/.*.tmp"])
    for d in out_dir.glob("*"):
        if d.is_dir() and not any(d.iterdir()):
            d.rmdir()


def run_sync(p: IngestParams, progress: bool = True) -> dict:
    """Sync every ``*.mcap`` under ``raw_dir``; write the report; returns it."""
    raw_dir, out_dir = Path(p.raw_dir), Path(p.out_dir)
    if not raw_dir.is_dir():
        raise SyncError(f"ingest.raw_dir {raw_dir} does not exist")
    files = sorted(raw_dir.rglob("*.mcap"))
    out_dir.mkdir(parents=True, exist_ok=True)
    _clean(out_dir)
    bar = tqdm(total=len(files), desc="sync", unit="file", disable=not progress)
    entries = []
    with ProcessPoolExecutor(max_workers=p.workers) as pool:
        for entry in pool.map(sync_file, files, [raw_dir] * len(files), [p] * len(files),
                              [False] * len(files)):
            entries.append(entry)
            bar.update()
            if entry["status"] == "skipped" and p.on_error == "fail":
                pool.shutdown(cancel_futures=True)
                break
    bar.close()
    claim_outputs(entries)
    report = _write_report(p, files, entries)
    bad = [e for e in entries if e["status"] == "skipped"]
    if bad and p.on_error == "fail":
        raise SyncError(f"{bad[0]['file']}: {bad[0]['reason']} (ingest.on_error: fail; "
                        f"set it to skip to go on; see {p.report})")
    return report


def _write_report(p: IngestParams, files: list[Path], entries: list[dict]) -> dict:
    counts = {s: sum(e["status"] == s for e in entries) for s in ("ok", "salvaged", "skipped")}
    not_run = [str(f) for f in files[len(entries):]]
    report = {
        "raw_dir": p.raw_dir, "out_dir": p.out_dir, "tick_hz": p.tick_hz,
        "files": len(files), **counts, "not_processed": not_run,
        "ticks": sum(e.get("ticks", 0) for e in entries if e["status"] != "skipped"),
        "ticks_without_depth": sum(e["depth"]["ticks_without_frame"] for e in entries
                                   if e["status"] != "skipped" and e["modalities"]["depth"]),
        "sessions": entries,
    }
    atomic_write_text(p.report, json.dumps(report, indent=2, default=_jsonable) + "\n")
    return report


def _jsonable(o):
    if isinstance(o, np.integer | np.floating):
        return o.item()
    raise TypeError(type(o))
