"""Shared by the benchmark scripts: write their figures to a JSON results file."""

from __future__ import annotations

import json
from pathlib import Path


def write_results(figures: dict, out: str | Path) -> None:
    """Write ``figures`` to ``out`` (folders created) and echo them."""
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(figures, indent=2) + "\n")
    print(json.dumps(figures, indent=2))
