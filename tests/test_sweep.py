"""The sweep table: validation losses of DVC experiments against their baseline, read from
``dvc exp show --json`` (its layout in DVC 3), never a test figure."""

from __future__ import annotations

import pytest

from hapticguide.pipeline import sweep


def revision(name: str, wd: float, losses: dict[str, float] | None) -> dict:
    metrics = {} if losses is None else {
        f"reports/training/{p}-{name}.json": {"data": {
            "protocol": p, "variant": label,
            "best_val_loss_mean": loss * (1.1 if p == "unseen" else 1.0), "test_MDE": 99.0}}
        for p in sweep.PROTOCOLS for label, (name, loss) in losses.items()}
    return {"rev": f"{name}000000", "name": name, "data": {
        "params": {"params.yaml": {"data": {"train": {"weight_decay": wd, "seeds": 3}}}},
        "metrics": metrics}}


def losses(r: float, rd: float) -> dict[str, tuple[str, float]]:
    """label -> (name, validation loss) of R and R+D."""
    return {"R": ("R", r), "R+D": ("RD", rd)}


def show() -> list[dict]:
    base = revision("main", 0.0, losses(1.0, 2.0))
    return [{"rev": "workspace", "data": {}},
            {**base, "experiments": [
                {"name": "wd-1", "revs": [revision("wd-1", 0.01, losses(0.99, 1.9))]},
                {"name": "queued", "revs": [revision("queued", 0.05, None)],
                 "executor": {"state": "queued"}},
                {"name": "running", "revs": [revision("running", 0.1, losses(1.0, 2.0))],
                 "executor": {"state": "running"}}]}]


def test_the_table_lists_finished_runs_relative_to_the_baseline() -> None:
    runs = sweep.runs_of(show(), "reports/training")
    assert [r.name for r in runs] == ["main", "wd-1"]  # not the queued or running ones
    rel = sweep.relative_changes(runs[1], runs[0])
    assert rel[("seen", "R")] == pytest.approx(-0.01)
    assert rel[("unseen", "R+D")] == pytest.approx(-0.05)
    text = sweep.sweep_markdown(runs, "main")
    assert "| experiment | train.weight_decay | seen R | seen R+D | unseen R | unseen R+D " \
           "| mean |" in text
    assert "| wd-1 | 0.01 | -1.00 | -5.00 | -1.00 | -5.00 | -3.00 |" in text
    assert "99" not in text and "test" not in text.lower()  # validation figures only


def test_an_unknown_baseline_is_named() -> None:
    with pytest.raises(ValueError, match=r"baseline 'nope'.*main"):
        sweep.sweep_markdown(sweep.runs_of(show(), "reports/training"), "nope")
