"""The normalized inputs of one fold of one variant: what the GRU, the ridge reference and
the adaptation all train and are scored on.

Per fold: the variant's windows (only those that have every modality it reads), normalized
with the fold's normalizer (``data/norm``; R, P, H fitted on its training sessions) and,
for depth variants, a latent normalizer fitted here on the training windows' latents (from
the fold's own VAE), split into the fold's training, validation and evaluation windows
(:func:`hapticguide.data.windows.evaluation_windows`: the same for every method). Only the
training sessions reach a normalizer. :func:`data_inputs` names the data folders they come
from, as the models' MLflow runs list them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from hapticguide import registry
from hapticguide.config import Params
from hapticguide.data.features import ModelData, model_state
from hapticguide.data.normalize import MinMaxNormalizer, norm_path
from hapticguide.data.windows import WindowArrays, evaluation_windows
from hapticguide.io import latents_path, load_latents

if TYPE_CHECKING:
    from hapticguide.data.folds import Fold


def data_inputs(params: Params, protocol: str, modality: str) -> list[str]:
    """The data folders a variant's models read, as ``dvc.yaml`` names them (MLflow
    dataset inputs): the window shards, and the protocol's latents for depth variants."""
    inputs = [params.windows.out_dir]
    if registry.variant(modality).frames:
        inputs.append(f"{params.vae.latents_dir}/{protocol}")
    return inputs


def window_latents(wa: WindowArrays, path: Path) -> np.ndarray:
    """``(n, steps, latent)`` latent means of each window tick; NaN where a tick has none."""
    z, table = load_latents(path)
    z = z.astype(np.float64)
    lat = pd.DataFrame({"participant": table.column("participant").to_numpy(zero_copy_only=False),
                        "session": table.column("session").to_numpy(zero_copy_only=False),
                        "t_ns": table.column("t_ns").to_numpy(), "row": np.arange(len(z))})
    n, steps = wa.t_ns.shape
    ticks = pd.DataFrame({"participant": np.repeat(wa.participant, steps),
                          "session": np.repeat(wa.session, steps),
                          "t_ns": wa.t_ns.reshape(-1)})
    rows = ticks.merge(lat, on=["participant", "session", "t_ns"], how="left")["row"]
    out = np.full((n * steps, z.shape[1]), np.nan)
    ok = rows.notna().to_numpy()
    out[ok] = z[rows[ok].astype(int).to_numpy()]
    return out.reshape(n, steps, z.shape[1])


@dataclass
class FoldData(ModelData):
    """Normalized model inputs of one set of windows, and the windows themselves.

    ``robot (n, steps, 5)``: normalized R on every tick (known robot data); ``state
    (n, obs, k)``: normalized P ⊕ H ⊕ D on the observed ticks; ``target (n, pred, 3)``:
    normalized P on the predicted ticks.
    """

    windows: WindowArrays


def usable(wa: WindowArrays, modality: str, latents: np.ndarray | None) -> np.ndarray:
    """Windows that have every modality the variant reads (on the observed ticks)."""
    ok = np.ones(len(wa), bool)
    for m in registry.variant(modality).modalities:
        ok &= (np.isfinite(latents[:, : wa.obs_steps]).all(axis=(1, 2)) if m.frames
               else wa.present[m.letter])
    return ok


def fold_inputs(wa: WindowArrays, modality: str, norm: MinMaxNormalizer,
                latents: np.ndarray | None) -> FoldData:
    """Normalized inputs and targets of windows ``wa`` (which must all be usable)."""
    obs, variant = wa.obs_steps, registry.variant(modality)
    values = {registry.PERSON: wa.P, **wa.vectors}
    if variant.frames:
        values[variant.frames.letter] = latents
    parts = {g: values[g][:, :obs] for g in variant.groups}
    return FoldData(robot=norm.transform(wa.R, registry.BASE),
                    state=model_state(parts, variant.groups, norm),
                    target=norm.transform(wa.P[:, obs:], registry.PERSON), windows=wa)


def merge_normalizers(a: MinMaxNormalizer, b: MinMaxNormalizer) -> MinMaxNormalizer:
    """One normalizer holding the groups of both (the shards' groups and the latents')."""
    da, db = a.to_dict(), b.to_dict()
    return MinMaxNormalizer.from_dict({**da, "groups": {**da["groups"], **db["groups"]}})


def fold_normalizer(params: Params, protocol: str, k: int, fold: Fold, wa: WindowArrays,
                    latents: np.ndarray | None) -> MinMaxNormalizer:
    """The fold's normalizer of the shards' groups plus, for depth variants, the latent's
    group fitted on the training windows' latents."""
    norm = MinMaxNormalizer.load(norm_path(params.folds.norm_dir, protocol, k))
    frames = registry.frame_modality()
    if latents is None or frames is None:
        return norm
    train = wa.in_sessions(fold.train)
    lat = MinMaxNormalizer({frames.letter: tuple(f"z{i}" for i in range(latents.shape[-1]))})
    lat.fit({frames.letter: latents[train][:, : wa.obs_steps]}, sessions=fold.train,
            protocol=protocol, fold=k)
    return merge_normalizers(norm, lat)


@dataclass
class FoldSetup:
    """One fold's normalizer and normalized train / validation / test inputs, and what
    further subsets of the same windows need (the adaptation's: :meth:`subset`)."""

    fold: int
    modality: str
    norm: MinMaxNormalizer
    train: FoldData
    val: FoldData
    test: FoldData
    excluded: int  # test-session windows outside the evaluation set
    entry: Fold  # the fold (its session lists)
    latents: np.ndarray | None  # (n, steps, latent) of every window (depth variants)
    usable: np.ndarray  # (n,) bool: the windows that have every modality the variant reads

    def subset(self, wa: WindowArrays, mask: np.ndarray) -> FoldData:
        """Normalized inputs of the windows of ``wa`` (the arrays this setup was prepared
        on) that ``mask`` selects; they must be usable."""
        return _subset(wa, mask, self.modality, self.norm, self.latents)


def _subset(wa: WindowArrays, mask: np.ndarray, modality: str, norm: MinMaxNormalizer,
            latents: np.ndarray | None) -> FoldData:
    return fold_inputs(wa.select(mask), modality, norm,
                       latents[mask] if latents is not None else None)


def prepare_fold(params: Params, protocol: str, modality: str, fold: Fold,
                 wa: WindowArrays) -> FoldSetup:
    """Inputs of one fold; only its training sessions reach its normalizers."""
    k = fold.fold
    latents = (window_latents(wa, latents_path(params.vae.latents_dir, protocol, k))
               if registry.variant(modality).frames else None)
    norm = fold_normalizer(params, protocol, k, fold, wa, latents)
    ok = usable(wa, modality, latents)
    test_mask = evaluation_windows(wa, fold)
    if not ok[test_mask].all():
        raise ValueError(f"{fold.name}: {int((~ok[test_mask]).sum())} evaluation windows "
                         f"lack a modality {registry.label(modality)} needs")
    setup = FoldSetup(k, modality, norm,
                      _subset(wa, wa.in_sessions(fold.train) & ok, modality, norm, latents),
                      _subset(wa, wa.in_sessions(fold.val) & ok, modality, norm, latents),
                      _subset(wa, test_mask, modality, norm, latents),
                      int((wa.in_sessions(fold.test) & ~test_mask).sum()), fold, latents, ok)
    if len(setup.train.target) == 0 or len(setup.val.target) == 0:
        raise ValueError(f"{fold.name}: no training or validation windows with "
                         f"{registry.label(modality)}'s modalities")
    return setup
