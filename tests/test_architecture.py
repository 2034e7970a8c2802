"""The package layers import only downward, without cycles, and serving runs without the
pipeline's tools (docs/architecture.md).

Layers, bottom to top: the modality registry (``registry``), the foundation modules
(``config``, ``geometry``, ``io``), ``data``, ``models``, ``evaluation``, then ``sim`` and
``serving`` (side by side, neither imports the other), ``pipeline``, and ``cli`` on top.
Every import counts, including those inside functions: a lazy import of a higher layer is
still a dependency on it.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).parents[1] / "src"
RANK = {"registry": -1, "config": 0, "geometry": 0, "io": 0, "data": 1, "models": 2,
        "evaluation": 3, "sim": 4, "serving": 4, "pipeline": 5, "cli": 6}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in (SRC / "hapticguide").rglob("*.py")}


def imports(name: str, top_level_only: bool = False) -> set[str]:
    """The ``hapticguide`` modules that module ``name`` imports."""
    tree = ast.parse(MODULES[name].read_text())
    out: set[str] = set()
    for node in tree.body if top_level_only else ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            base = node.module if node.level == 0 else None
            if base:
                out |= {base, *(f"{base}.{a.name}" for a in node.names)}
    return {m for m in out if m in MODULES and m != name}


def layer(name: str) -> str:
    parts = name.split(".")
    return parts[1] if len(parts) > 1 else "config"  # the package itself: foundation


def test_every_module_is_in_a_layer() -> None:
    assert {layer(m) for m in MODULES} <= set(RANK), sorted({layer(m) for m in MODULES})


@pytest.mark.parametrize("name", sorted(MODULES))
def test_imports_only_go_down(name: str) -> None:
    mine = layer(name)
    wrong = {m for m in imports(name) if layer(m) != mine
             and RANK[layer(m)] >= RANK[mine]}
    assert not wrong, f"{name} ({mine}) imports {sorted(wrong)} of the same or a higher layer"


def test_no_import_cycles() -> None:
    graph = {m: imports(m) for m in MODULES}
    state: dict[str, int] = {}
    cycles = []

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                cycles.append([*path[path.index(n):], n])
            elif n not in state:
                visit(n, [*path, n])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not cycles, cycles


SERVE_SCRIPT = r"""
import sys

BLOCKED = set(sys.argv[2].split(","))
sys.modules.update(dict.fromkeys(BLOCKED))  # None: import fails, find_spec finds nothing

from pathlib import Path
import numpy as np
from hapticguide.data.normalize import MinMaxNormalizer
from hapticguide.models.gru import GRUConfig, ResidualGRU, save_gru
from hapticguide.serving.export import check_export, export_checkpoint
from hapticguide.serving.predictor import Predictor, RobotPlan
from hapticguide.serving.ticks import Tick

out = Path(sys.argv[1])
rng = np.random.default_rng(0)
norm = MinMaxNormalizer({"R": "abcde", "P": "xyz"}).fit(
    {"R": rng.normal(size=(50, 5)), "P": rng.normal(size=(50, 3))})
config = {"modality": "R", "n_robot": 5, "n_state": 3, "hidden": 8, "obs_steps": 8,
          "pred_steps": 12, "tick_hz": 4.0, "groups": ["P"]}
save_gru(out / "m.pt", ResidualGRU(5, 3, 8), GRUConfig.from_dict(config), norm, {})
p = Predictor.load(out / "m.pt")
for i in range(9):
    p.push(Tick(i * 250_000_000, np.array([0.1 * i, 0, 0]), np.array([0.1 * i - 0.8, 0, 0]),
                np.array([0.4, 0.4])))
pred = p.predict(RobotPlan(np.zeros((12, 3)), np.full((12, 2), 0.4)))
assert pred.world.shape == (12, 3) and np.isfinite(pred.world).all()
export_checkpoint(out / "m.pt", out / "m.pt2")
robot, state = np.zeros((2, 20, 5)), np.zeros((2, 8, 3))
assert check_export(out / "m.pt2", out / "m.pt", robot, state) < 1e-5
import hapticguide.serving.live_sync, hapticguide.serving.replay  # noqa: E401
import hapticguide.serving.serve, hapticguide.serving.play  # noqa: E401 (the ros extra)
print("served", sorted(m for m, v in sys.modules.items() if v is not None
                      and m.split(".")[0] in BLOCKED))
"""


def test_serving_runs_without_dvc_mlflow_or_pandas(tmp_path: Path) -> None:
    """What ``pip install hapticguide[serve]`` installs is enough for ``Predictor`` and
    ``export``: with dvc, mlflow and pandas made unimportable, both work end to end."""
    run = subprocess.run([sys.executable, "-c", SERVE_SCRIPT, str(tmp_path),
                          "dvc,mlflow,pandas"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "served []" in run.stdout
