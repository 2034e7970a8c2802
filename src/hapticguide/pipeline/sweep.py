"""The validation table of a DVC experiment sweep (``hapticguide sweep-table``).

DVC runs the sweep (``dvc exp run --queue -S 'train.x=a,b'``) and keeps each experiment's
``reports/training/<protocol>-<variant>.json``
(:func:`hapticguide.pipeline.train.training_summary`);
this reads them from ``dvc exp show --json`` and tabulates, per experiment, the params it
changed and each (protocol, variant)'s validation loss relative to a baseline revision,
with the mean over the pairs. Only validation figures: a sweep must not choose on test
windows, so the table has none.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from hapticguide import registry

PROTOCOLS = ("seen", "unseen")
METRIC = "best_val_loss_mean"


@dataclass
class Run:
    """One revision of ``dvc exp show``: its name, ``params.yaml`` and training metrics."""

    name: str
    params: dict[str, Any]
    #: (protocol, variant label) -> reports/training/<protocol>-<variant>.json
    training: dict[tuple[str, str], dict]


def _flat(d: Mapping[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    for k, v in d.items():
        if isinstance(v, Mapping):
            yield from _flat(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def runs_of(show: Sequence[Mapping[str, Any]], report_dir: str) -> list[Run]:
    """The baseline commits and their finished experiments in ``dvc exp show --json``
    (executor state ``success``; an experiment applied or pulled has no executor)."""
    out = []

    def run(name: str, data: Mapping[str, Any]) -> Run | None:
        metrics = data.get("metrics") or {}
        training = {(p, v.label): figures for p in PROTOCOLS for v in registry.variants()
                    if (figures := metrics.get(f"{report_dir}/{p}-{v.name}.json",
                                               {}).get("data"))}
        if not training:
            return None  # queued, running, failed, or a revision before the metric existed
        return Run(name, dict(_flat(data["params"]["params.yaml"]["data"])), training)

    for entry in show:
        if entry.get("rev") == "workspace":
            continue
        base = run(entry.get("name") or entry["rev"][:7], entry.get("data") or {})
        if base is not None:
            out.append(base)
        for exp in entry.get("experiments") or []:
            if (exp.get("executor") or {}).get("state", "success") != "success":
                continue  # queued or running: its files are still the baseline's
            rev = exp["revs"][0]
            found = run(exp.get("name") or rev["rev"][:7], rev.get("data") or {})
            if found is not None:
                out.append(found)
    return out


def relative_changes(run: Run, baseline: Run) -> dict[tuple[str, str], float]:
    """(protocol, variant) -> relative change of the validation loss against ``baseline``."""
    return {pair: figures[METRIC] / baseline.training[pair][METRIC] - 1
            for pair, figures in run.training.items() if pair in baseline.training}


def sweep_markdown(runs: Sequence[Run], baseline: str) -> str:
    """Markdown: the changed params of each run and its relative validation losses."""
    by_name = {r.name: r for r in runs}
    if baseline not in by_name:
        raise ValueError(f"baseline {baseline!r} is not among the finished revisions "
                         f"{sorted(by_name)}")
    base = by_name[baseline]
    changed = sorted({k for r in runs for k, v in r.params.items()
                      if base.params.get(k) != v})
    pairs = [(p, v.label) for p in PROTOCOLS for v in registry.variants()
             if (p, v.label) in base.training]
    head = ["experiment", *changed, *(f"{p} {v}" for p, v in pairs), "mean"]
    lines = [f"Validation loss ({METRIC}: the kept epochs, a fold's seed mean, mean over "
             f"folds) relative to `{baseline}`, in %; negative is better. Baseline "
             "values: " + ", ".join(f"{p} {v} {base.training[(p, v)][METRIC]:.6f}"
                                    for p, v in pairs) + ".", "",
             "| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for r in runs:
        rel = relative_changes(r, base)
        if r is not base and r.params == base.params and not any(rel.values()):
            continue  # another commit of the same baseline (code changes only)
        cells = [f"{100 * rel[pair]:+.2f}" if pair in rel else "—" for pair in pairs]
        mean = sum(rel.values()) / len(rel) if rel else float("nan")
        lines.append("| " + " | ".join([r.name, *(str(r.params.get(k)) for k in changed),
                                        *cells, f"{100 * mean:+.2f}"]) + " |")
    return "\n".join(lines) + "\n"


def dvc_exp_show(rev: str | None = None, commits: int = 1) -> list[dict[str, Any]]:
    """``dvc exp show --json`` of the repository in the working directory: the
    experiments of ``commits`` commits back from ``rev`` (default HEAD)."""
    cmd = [sys.executable, "-m", "dvc", "exp", "show", "--json", "-n", str(commits),
           *(["--rev", rev] if rev else [])]
    done = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(done.stdout)
