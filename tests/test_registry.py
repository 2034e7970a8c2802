"""The modality registry is the one place that spells variants and modality letters.

Every other module of the package reads the letters (``R``, ``P``, ``H``, ``D``), the
variant names (``RH``, ...) and their labels (``R+H``, ...) from
:mod:`hapticguide.registry`, so a new stream is one declaration there (see
``tests/test_toy_modality.py``). ``config.py`` only validates against it.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

from hapticguide import registry

SRC = Path(__file__).parents[1] / "src" / "hapticguide"
ALLOWED = {SRC / "registry.py"}


def spelled() -> set[str]:
    """Every spelling the registry owns: letters, variant names and labels."""
    return {registry.BASE, *registry.groups(), *(v.name for v in registry.variants()),
            *(v.label for v in registry.variants())}


def docstrings(tree: ast.AST) -> set[int]:
    """``id`` of every docstring node (they may name variants in prose)."""
    out = set()
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list) and body and isinstance(body[0], ast.Expr) \
                and isinstance(body[0].value, ast.Constant):
            out.add(id(body[0].value))
    return out


def literals(path: Path) -> list[tuple[int, str]]:
    """``(line, text)`` of the string constants of ``path`` that spell a registry name,
    alone or as a part of a name such as ``ridge_RH`` (split at ``_``, ``+``, ``-``, ``/``)."""
    tree = ast.parse(path.read_text())
    skip, names = docstrings(tree), spelled()
    multi = {n for n in names if len(n) > 1}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) \
                and id(node) not in skip:
            text = node.value
            if text in names or any(part in multi for part in re.split(r"[_+\-/]", text)):
                found.append((node.lineno, text))
    return found


def test_the_paper_variants_and_their_labels() -> None:
    assert [v.name for v in registry.variants()] == ["R", "RH", "RD", "RHD"]
    assert [v.label for v in registry.variants()] == ["R", "R+H", "R+D", "R+H+D"]
    assert registry.variant("RHD").groups == ("P", "H", "D")
    assert registry.variant("RD").frames is registry.DEPTH
    assert registry.label("delayed_robot") == "delayed_robot"
    with pytest.raises(ValueError, match=r"\['R', 'RH', 'RD', 'RHD'\]"):
        registry.variant("RDH")


def test_the_checker_finds_a_spelled_variant(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text('"""Docstrings may say R+H."""\nX = {"RH": 1, "ridge_RD": 2, "P": 3}\n'
                   'Y = f"{1}R+D"\n')
    assert sorted(text for _, text in literals(bad)) == ["P", "R+D", "RH", "ridge_RD"]


@pytest.mark.parametrize("path", sorted(set(SRC.rglob("*.py")) - ALLOWED),
                         ids=lambda p: str(p.relative_to(SRC)))
def test_no_module_spells_a_variant_or_a_modality_letter(path: Path) -> None:
    assert not literals(path), (f"{path.relative_to(SRC)} spells registry names; read them "
                                f"from hapticguide.registry: {literals(path)}")
