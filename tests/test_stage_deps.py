"""``dvc.yaml`` lists, for every stage, exactly the modules its entry point imports.

A stage whose code changes must rerun, and no other: ``dvc status`` is only right when each
stage's deps hold every ``src/hapticguide`` module the stage can execute (its entry script,
``hapticguide.cli``'s top-level imports, the module of its subcommand, and everything those
import, at any depth, including imports inside functions) and no module it cannot.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest
import yaml

from hapticguide.cli import PROTOCOL_STAGES
from hapticguide.config import Params
from hapticguide.data.fold_inputs import data_inputs
from hapticguide.pipeline.stage_identity import train_stage

ROOT = Path(__file__).parents[1]
SRC = ROOT / "src"
#: subcommand -> module, for the stages that are not in cli.PROTOCOL_STAGES
STAGE_MODULES = {"simulate": "hapticguide.sim.simulate",
                 "calibrate": "hapticguide.sim.calibration", "sync": "hapticguide.pipeline.sync",
                 "windows": "hapticguide.pipeline.windows", "train": "hapticguide.pipeline.train",
                 "report": "hapticguide.pipeline.report", "adapt": "hapticguide.pipeline.adapt",
                 "track": "hapticguide.pipeline.track"}


def module_file(name: str) -> Path | None:
    base = SRC / Path(*name.split("."))
    for f in (base.with_suffix(".py"), base / "__init__.py"):
        if f.is_file():
            return f
    return None


def _type_checking(node: ast.AST) -> bool:
    """An ``if TYPE_CHECKING:`` block: imports for type checkers, never executed."""
    test = getattr(node, "test", None)
    return isinstance(node, ast.If) and (
        (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING")
        or (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"))


def _executed(tree: ast.AST) -> list[ast.AST]:
    """Every node of ``tree`` outside ``if TYPE_CHECKING:`` blocks."""
    out, todo = [], [tree]
    while todo:
        node = todo.pop()
        if _type_checking(node):
            todo += node.orelse
            continue
        out.append(node)
        todo += list(ast.iter_child_nodes(node))
    return out


def imported(path: Path, top_level_only: bool = False) -> set[str]:
    """``hapticguide`` modules that ``path`` imports when it runs (submodules of ``from x
    import y``; not the type checkers' imports)."""
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else _executed(tree)
    out: set[str] = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("hapticguide")}
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("hapticguide"):
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names
                    if module_file(f"{node.module}.{a.name}")}
    return {m for m in out if module_file(m)}


def closure(roots: set[str]) -> set[Path]:
    """Files of ``roots`` and of everything they import, with their packages' __init__."""
    todo, seen = list(roots), set()
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        parts = name.split(".")
        todo += [".".join(parts[:i]) for i in range(1, len(parts))]  # packages run first
        todo += sorted(imported(module_file(name)))
    return {module_file(m).relative_to(ROOT) for m in seen}


def stage_code(cmd: str) -> set[Path]:
    script = ROOT / cmd.split()[1]
    sub = re.search(r'main\(\["(\w+)"', script.read_text()).group(1)
    module = STAGE_MODULES.get(sub) or PROTOCOL_STAGES[sub][0]
    cli = SRC / "hapticguide" / "cli.py"  # only its top level runs for every command
    return {cli.relative_to(ROOT), *closure({"hapticguide", *imported(cli, True), module})}


def stages() -> dict[str, dict]:
    """Each stage's declaration (a ``foreach`` stage's ``do`` body)."""
    return {name: entry.get("do", entry)
            for name, entry in yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"].items()}


@pytest.mark.parametrize("name", sorted(stages()))
def test_stage_deps_are_exactly_the_code_it_imports(name: str) -> None:
    stage = stages()[name]
    code = stage_code(stage["cmd"])
    deps = [d for d in stage["deps"] if d.startswith("src/")]
    missing = sorted(str(f) for f in code
                     if not any(str(f) == d or str(f).startswith(d.rstrip("/") + "/")
                                for d in deps))
    assert not missing, f"dvc.yaml stage {name} misses deps {missing}"
    unused = [d for d in deps
              if not any(str(f) == d or str(f).startswith(d.rstrip("/") + "/") for f in code)]
    assert not unused, f"dvc.yaml stage {name} lists code it never imports: {unused}"


@pytest.mark.parametrize(("module", "expected"), [
    # a metric: the stages that score predictions (the adaptation scores its own), never a
    # training or the simulation
    ("evaluation/metrics.py", {"calibrate", "track", "report", "adapt"}),
    # the GRU: the stages that train or adapt it, not the VAE, the ridge or the baselines
    ("models/gru.py", {"train", "adapt", "track"}),  # track: it logs replayed GRU models
    # the VAE: its own training and the latents, not the GRU's training
    ("models/vae.py", {"vae", "latents"}),
])
def test_an_edit_reruns_exactly_the_stages_that_compute_with_it(module: str,
                                                              expected: set[str]) -> None:
    path = f"src/hapticguide/{module}"
    flagged = {name for name, stage in stages().items() if path in stage["deps"]}
    assert flagged == expected


def resolved() -> dict[str, tuple[set[str], set[str]]]:
    """Every stage as DVC resolves it (``train@seen-R``): its file deps and its outs."""
    from dvc.dependency.param import ParamsDependency
    from dvc.repo import Repo

    with Repo(str(ROOT)) as repo:
        return {s.addressing: ({d.def_path for d in s.deps
                                if not isinstance(d, ParamsDependency)},
                               {o.def_path for o in s.outs}) for s in repo.index.stages}


def rerun_by(path: str) -> set[str]:
    """The stages ``dvc repro`` reruns after an edit of ``path``: those that list it, and
    every stage that reads (a path at, above or below) an output of one of them."""
    graph = resolved()

    def overlaps(a: str, b: str) -> bool:
        return a == b or a.startswith(b.rstrip("/") + "/") or b.startswith(a.rstrip("/") + "/")

    flagged = {name for name, (deps, _) in graph.items() if path in deps}
    while True:
        outs = {o for name in flagged for o in graph[name][1]}
        more = {name for name, (deps, _) in graph.items()
                if any(overlaps(d, o) for d in deps for o in outs)} - flagged
        if not more:
            return flagged
        flagged |= more


def _train(*variants: str) -> set[str]:
    return {f"train@{p}-{v}" for p in ("seen", "unseen") for v in variants}


SCORING = {"track", "report"}  # what reads every prediction file


@pytest.mark.parametrize(("module", "expected"), [
    ("evaluation/metrics.py", {"calibrate", "adapt@R"} | SCORING),
    ("models/gru.py", _train("R", "RH", "RD", "RHD") | {"adapt@R"} | SCORING),
    # R and R+H read no depth latent: a new VAE retrains the depth variants only (and
    # the ridge reference, which fits every variant in one stage)
    ("models/vae.py", {"vae@seen", "vae@unseen", "latents@seen", "latents@unseen",
                       "ridge@seen", "ridge@unseen"} | _train("RD", "RHD") | SCORING),
])
def test_an_edit_reruns_downstream_only_the_stages_that_read_its_results(
        module: str, expected: set[str]) -> None:
    assert rerun_by(f"src/hapticguide/{module}") == expected


def test_each_variant_stage_reads_the_data_of_its_variant(real_params: Params) -> None:
    """The per-variant stages are the variants of the params, and each declares the data
    folders its models read (:func:`data_inputs`: the latents only with depth)."""
    graph = resolved()
    protocols = ("seen", "unseen")
    trains = {n for n in graph if n.startswith("train@")}
    assert trains == {train_stage(p, v) for p in protocols for v in real_params.train.modalities}
    assert {n for n in graph if n.startswith("adapt@")} == {
        f"adapt@{v}" for v in real_params.adapt.modalities}
    latents = {f"{real_params.vae.latents_dir}/{p}" for p in protocols}
    for p in protocols:
        for v in real_params.train.modalities:
            reads = set(data_inputs(real_params, p, v))
            assert graph[train_stage(p, v)][0] & (latents | reads) == reads
    for v in real_params.adapt.modalities:
        reads = set(data_inputs(real_params, "unseen", v))
        assert graph[f"adapt@{v}"][0] & (latents | reads) == reads
