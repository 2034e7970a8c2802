"""Project conventions a newcomer and CI rely on."""

from __future__ import annotations

import configparser
import itertools
import re
from pathlib import Path

import yaml

from hapticguide.config import parse_params

ROOT = Path(__file__).resolve().parents[1]


def quick_start_commands() -> list[str]:
    """The shell lines of the README's quick-start section's code blocks."""
    text = (ROOT / "README.md").read_text()
    section = text.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    blocks = section.split("```bash\n")[1:]
    return [b.split("```", 1)[0].strip() for b in blocks]


def test_readme_has_two_commands_setup_and_run_and_setup_and_test():
    run, test = quick_start_commands()
    for cmd in (run, test):
        assert "pip install -q torch==2.13.0" in cmd  # the CPU build first
        assert "\n" not in cmd  # one command line each
    assert run.endswith("dvc repro")
    assert test.endswith("python -m pytest")


def test_ci_runs_the_readme_test_command():
    _, test = quick_start_commands()
    lines = [ln.strip() for ln in (ROOT / ".ci" / "run").read_text().splitlines()]
    assert test in lines


def test_dvc_analytics_and_update_checks_are_off():
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / ".dvc" / "config")
    assert cfg["core"]["analytics"] == "false"
    assert cfg["core"]["check_update"] == "false"


def test_readme_experiment_overrides_are_valid_params():
    """Every ``dvc exp run -S key=value`` command the README shows names existing
    parameters and, all its overrides applied together, gives a valid params file (a
    renamed key would otherwise fail only for a user). A sweep (``-S 'key=a,b'``, DVC's
    grid) is checked at every point of its grid."""
    text = (ROOT / "README.md").read_text().replace("\\\n", " ")
    commands = [re.findall(r"-S\s+(\S+)", ln) for ln in text.splitlines()
                if ln.strip().startswith("dvc exp run")]
    assert ["train.batch_size=128" in c for c in commands].count(True) == 1  # paper scale
    assert any("," in o for c in commands for o in c)  # the regularization sweep
    for overrides in filter(None, commands):
        grid = [(key, values.split(",")) for key, values in
                (o.strip("'\"").split("=", 1) for o in overrides)]
        for point in itertools.product(*(values for _, values in grid)):
            data = yaml.safe_load((ROOT / "params.yaml").read_text())
            for (key, _), value in zip(grid, point, strict=True):
                *path, last = key.split(".")
                node = data
                for part in path:
                    node = node[part]
                assert last in node, f"README override {key}: no such parameter"
                node[last] = yaml.safe_load(value)
            parse_params(data, f"params.yaml with -S {' -S '.join(overrides)} at {point}")
