"""Checkpoint files of the trained networks: writing, reading, one-line errors.

Checkpoints are plain ``torch.save`` dicts loaded with ``weights_only=True`` (no code is
unpickled), written atomically. A file that is not one (a truncated download, a text
file, another project's model) must say so in one line that names the file and what was
expected, not end in a stack trace from deep inside ``torch.load``.

Contents (``data/README.md``, sections ``models/gru`` and ``models/vae``): a GRU
checkpoint holds ``state_dict``, ``config`` (variant, sizes, feature groups, ticks),
``normalizer`` (its fold's min/max) and ``info`` (best epoch, seed, ...); a VAE checkpoint
``state_dict``, ``config`` and what the ``vae`` stage adds. Each network's reader and
writer live beside it (:func:`hapticguide.models.gru.load_gru`,
:func:`hapticguide.models.vae.load_vae`), so a stage that uses one network does not depend
on the other's code.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from hapticguide.io import atomic_path


class CheckpointError(ValueError):
    """A file that is not a usable checkpoint of the expected kind."""


def read_checkpoint(path: Path | str, kind: str, keys: tuple[str, ...]) -> dict[str, Any]:
    """The checkpoint dict of ``path``, which must hold ``keys`` (``kind``: for messages)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such {kind} checkpoint file")
    try:
        ckpt = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as err:  # torch raises pickle, zip and runtime errors alike
        raise CheckpointError(f"{path}: not a {kind} checkpoint (expected a torch.save file "
                              f"of a dict with {', '.join(keys)}; torch.load failed with "
                              f"{type(err).__name__})") from None
    missing = [k for k in keys if not isinstance(ckpt, dict) or k not in ckpt]
    if missing:
        raise CheckpointError(f"{path}: not a {kind} checkpoint: it lacks {missing} "
                              f"(expected {', '.join(keys)})")
    return ckpt


def load_weights(model: torch.nn.Module, ckpt: dict[str, Any], path: Path | str,
                 kind: str) -> None:
    """``model.load_state_dict`` with the mismatch reported in one line."""
    try:
        model.load_state_dict(ckpt["state_dict"])
    except RuntimeError as err:
        first = str(err).strip().splitlines()[0]
        raise CheckpointError(f"{path}: the {kind} weights do not match the checkpoint's "
                              f"config: {first}") from None


def save_checkpoint(ckpt: Mapping[str, Any], path: Path | str) -> Path:
    """``torch.save`` of a plain-typed dict to a temporary file, then rename over ``path``."""
    with atomic_path(path) as tmp:
        torch.save(dict(ckpt), tmp)
    return Path(path)
