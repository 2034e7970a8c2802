"""What produced a run: the DVC stage, the params it reads, its inputs' hashes, the commit.

A stage's MLflow parent run is keyed by this identity (README, "Experiment tracking"), so a
rerun of the same stage on the same inputs reuses its parent while any change of a param
the stage declares, of an input file or of the code makes a new one, and two DVC
experiments never share a parent unless they computed the same thing.

The stage's declaration is read from ``dvc.yaml`` itself (its ``params`` and ``deps``,
with ``matrix`` and ``foreach`` expanded and ``${...}`` filled from the run's own
parameters), so what identifies a run is exactly what DVC watches. Inputs are hashed the
way DVC hashes them (:func:`dvc_md5`: a file's md5, a folder's ``<md5>.dir``), so every
hash here can be found in ``dvc.lock``; DVC itself offers no hashes to a running stage.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

import yaml

from hapticguide.config import Params

#: files DVC never hashes (``.dvcignore``: Python caches are not code dependencies)
IGNORED_PARTS = ("__pycache__",)
IGNORED_SUFFIXES = (".pyc",)
_VAR = re.compile(r"\$\{\s*([\w.]+)\s*\}")


def _file_md5(path: Path) -> str:
    h = hashlib.md5()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def dvc_md5(path: Path | str) -> str:
    """DVC's hash of a dependency: a file's md5, or for a folder the md5 of the sorted JSON
    list of its files' ``{"md5", "relpath"}`` plus ``.dir``; ``"missing"`` if absent."""
    path = Path(path)
    if path.is_file():
        return _file_md5(path)
    if not path.is_dir():
        return "missing"
    entries = sorted(
        ({"md5": _file_md5(f), "relpath": f.relative_to(path).as_posix()}
         for f in path.rglob("*")
         if f.is_file() and not set(IGNORED_PARTS) & set(f.parts)
         and f.suffix not in IGNORED_SUFFIXES),
        key=lambda e: e["relpath"])
    return hashlib.md5(json.dumps(entries, sort_keys=True).encode()).hexdigest() + ".dir"


def _lookup(values: Mapping[str, Any], dotted: str) -> Any:
    node: Any = values
    for part in dotted.split("."):
        node = node[part]
    return node


def _fill(text: str, values: Mapping[str, Any]) -> Any:
    """``${a.b}`` of ``text`` from ``values``; a whole-string reference keeps its type."""
    whole = _VAR.fullmatch(text)
    if whole:
        return _lookup(values, whole.group(1))
    return _VAR.sub(lambda m: str(_lookup(values, m.group(1))), text)


@cache
def _dvc_yaml(path: Path) -> dict[str, Any]:
    return yaml.safe_load(path.read_text())["stages"]


def _entries(params: Params, dvc_yaml: Path) -> dict[str, tuple[dict[str, Any], dict]]:
    """Every stage of ``dvc_yaml`` as DVC names it (``ridge@seen`` for a matrix entry,
    ``train@seen-R`` for a ``foreach`` key): its declaration and the values its ``${...}``
    are filled from."""
    values = params.model_dump(mode="json")
    out: dict[str, tuple[dict[str, Any], dict]] = {}
    for name, entry in _dvc_yaml(dvc_yaml).items():
        if "foreach" in entry:
            for key, item in entry["foreach"].items():
                filled = {k: _fill(v, values) if isinstance(v, str) else v
                          for k, v in item.items()}
                out[f"{name}@{key}"] = (entry["do"], {**values, "item": filled})
            continue
        if "matrix" not in entry:
            out[name] = (entry, values)
            continue
        axes = {k: _fill(v, values) if isinstance(v, str) else v
                for k, v in entry["matrix"].items()}
        for combo in itertools.product(*axes.values()):
            item = dict(zip(axes, combo, strict=True))
            out[f"{name}@" + "-".join(str(v) for v in item.values())] = (
                entry, {**values, "item": item})
    return out


def declared(stage: str, params: Params, dvc_yaml: Path) -> tuple[list[str], list[str]]:
    """``(deps, params keys)`` of ``stage`` (``ridge@seen``, ``train@seen-R``) as DVC
    resolves them with these parameters."""
    entries = _entries(params, dvc_yaml)
    if stage not in entries:
        name = stage.partition("@")[0]
        if name not in _dvc_yaml(dvc_yaml):
            raise ValueError(f"{dvc_yaml} has no stage {name!r}")
        raise ValueError(f"{dvc_yaml}: stage {name!r} has no entry {stage!r}")
    entry, scope = entries[stage]
    return ([str(_fill(d, scope)) for d in entry.get("deps", [])],
            [str(p) for p in entry.get("params", [])])


def declared_outs(stage: str, params: Params, dvc_yaml: Path) -> list[str]:
    """The outputs (and metrics and plots files) ``stage`` declares, resolved as DVC does."""
    entries = _entries(params, dvc_yaml)
    if stage not in entries:
        raise ValueError(f"{dvc_yaml} has no stage {stage!r}")
    entry, scope = entries[stage]
    items = [o for key in ("outs", "metrics", "plots") for o in entry.get(key, [])]
    return [str(_fill(next(iter(o)) if isinstance(o, dict) else o, scope)) for o in items]


def train_stage(protocol: str, variant: str) -> str:
    """The DVC stage that trains ``variant``'s GRU on ``protocol`` (``train@seen-RH``)."""
    return f"train@{protocol}-{variant}"


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:16]


def flatten(values: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested params as ``{"train.lr": 0.003, ...}`` (MLflow params are flat)."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


@dataclass(frozen=True)
class StageIdentity:
    """One execution's identity (see the module docstring).

    ``content_key`` covers the stage, its params and its inputs; ``key`` adds the commit.
    """

    stage: str
    params: dict[str, Any]  # the declared params, flattened
    deps: dict[str, str]  # dependency path -> DVC md5
    code_paths: tuple[str, ...]  # which deps are code (the rest is data)
    commit: str
    experiment: str | None = None  # DVC_EXP_NAME, set by DVC for named/queued experiments
    content_key: str = field(init=False)
    key: str = field(init=False)

    def __post_init__(self) -> None:
        content = _digest([self.stage, self.params, self.deps])
        object.__setattr__(self, "content_key", content)
        object.__setattr__(self, "key", _digest([content, self.commit]))

    @property
    def params_hash(self) -> str:
        return _digest(self.params)

    @property
    def code_hash(self) -> str:
        return _digest({p: self.deps[p] for p in self.code_paths})

    @property
    def data(self) -> dict[str, str]:
        """The data inputs' hashes (DVC md5s, as in ``dvc.lock``)."""
        return {p: h for p, h in self.deps.items() if p not in self.code_paths}

    def tags(self) -> dict[str, str]:
        """MLflow tags every run of this execution carries."""
        tags = {"stage": self.stage, "git_commit": self.commit, "identity": self.key,
                "content_key": self.content_key, "params_hash": self.params_hash,
                "code_hash": self.code_hash,
                **{f"data.{path}": md5 for path, md5 in self.data.items()}}
        if self.experiment:
            tags["dvc_exp_name"] = self.experiment
        return tags

    @property
    def label(self) -> str:
        """Short name for run names: the DVC experiment, else the identity's prefix."""
        return self.experiment or self.key[:8]


def _is_code(path: str) -> bool:
    return path.startswith(("src/", "stages/")) or path.endswith(".py")


def stage_identity(stage: str, params: Params, root: Path, commit: str) -> StageIdentity:
    """The identity of running ``stage`` now with ``params`` (paths relative to ``root``).

    Outside a DVC project (no ``root/dvc.yaml``: the package used on its own) nothing
    declares the stage's inputs, so every parameter counts and no file does.
    """
    values = params.model_dump(mode="json")
    if (root / "dvc.yaml").is_file():
        deps, keys = declared(stage, params, root / "dvc.yaml")
        chosen = flatten({k: _lookup(values, k) for k in keys})
    else:
        deps, chosen = [], flatten(values)
    hashes = {d: dvc_md5(root / d) for d in deps}
    return StageIdentity(stage=stage, params=chosen, deps=hashes,
                         code_paths=tuple(d for d in deps if _is_code(d)), commit=commit,
                         experiment=os.environ.get("DVC_EXP_NAME") or None)
