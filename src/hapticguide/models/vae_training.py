"""Training of the depth VAE (:class:`~hapticguide.models.vae.DepthVAE`) on depth frames.

Pure model training, no files and no MLflow (the ``vae`` stage,
:mod:`hapticguide.pipeline.depth_latents`, reads the frames, logs and writes the
checkpoints):

- :func:`fit_vae`: Adam on the masked ELBO of :meth:`DepthVAE.loss`, minibatches shuffled
  by a generator seeded with ``seed`` (weights and sampling use ``torch.manual_seed(seed)``),
  the deterministic loss on the validation frames after every epoch, and the weights of the
  epoch with the lowest one returned (the last epoch when there is no validation frame);
- :func:`evaluate`: the deterministic losses (``z = mu``) and the valid-pixel RMSE in mm;
- :func:`torch_settings`: the CPU thread count for a block. For a fixed seed, torch build,
  machine and thread count a fit is reproduced bit for bit.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import torch

from hapticguide.models.vae import DEFAULT_CHANNELS, DepthVAE, scale_depth

INFERENCE_BATCH = 512  # frames per forward pass of evaluation (and of the latents stage)


class DepthDataError(ValueError):
    """Depth frames that cannot train or feed a VAE (none, or inconsistent shapes)."""


@contextmanager
def torch_settings(threads: int) -> Iterator[None]:
    """The CPU thread count for a block; restored afterwards.

    Not ``torch.use_deterministic_algorithms``: the VAE's CPU operators are deterministic
    for a fixed thread count without it (a rerun reproduces ``dvc.lock``'s checkpoints and
    latents), and the switch costs 1.7-3.5 s per stage: it imports ``torch._inductor``."""
    old_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(old_threads)


@torch.inference_mode()
def evaluate(model: DepthVAE, frames: np.ndarray, beta: float,
             batch_size: int = INFERENCE_BATCH) -> dict[str, float]:
    """Deterministic losses (``z = mu``) per frame, and the valid-pixel RMSE in mm."""
    if len(frames) == 0:
        return {}
    model.eval()
    tot = {"loss": 0.0, "recon_loss": 0.0, "kl": 0.0}
    sq, valid = 0.0, 0
    for i in range(0, len(frames), batch_size):
        x, mask = scale_depth(frames[i:i + batch_size], model.max_depth_mm)
        out = model(x, sample=False)
        terms = model.loss(x, mask, out, beta)
        k = x.shape[0]
        tot["loss"] += terms.loss.item() * k
        tot["recon_loss"] += terms.recon.item() * k
        tot["kl"] += terms.kl.item() * k
        sq += terms.recon.item() * k
        valid += int(mask.sum())
    res = {k: v / len(frames) for k, v in tot.items()}
    res["rmse_mm"] = math.sqrt(sq / valid) * model.max_depth_mm if valid else math.nan
    return res


@dataclass
class FitResult:
    """What :func:`fit_vae` returns: the selected epoch's weights and the loss history."""

    model: DepthVAE
    epoch: int  # selected epoch, 1-based
    val_loss: float  # its validation loss (nan without validation frames)
    selection: str  # "val_loss" or "last_epoch"
    history: list[dict[str, float]] = field(default_factory=list)


def fit_vae(train_frames: np.ndarray, val_frames: np.ndarray, *, epochs: int,
            batch_size: int, lr: float, beta: float, latent_dim: int, max_depth_mm: float,
            seed: int, channels: tuple[int, ...] = DEFAULT_CHANNELS,
            on_epoch: Callable[[int, dict[str, float]], None] | None = None) -> FitResult:
    """Train a :class:`DepthVAE` on ``train_frames`` (uint16 mm ``(N, H, W)``).

    Adam, minibatches shuffled by a generator seeded with ``seed`` (weights and sampling
    use ``torch.manual_seed(seed)``). After each epoch the deterministic loss on
    ``val_frames`` is computed; the weights of the epoch with the lowest one are returned
    (the first such epoch on ties). ``on_epoch(epoch, metrics)`` is called after each epoch.
    """
    if len(train_frames) == 0:
        raise DepthDataError("no training frames")
    _, h, w = train_frames.shape
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    # channels-last (NHWC) weights and batches: a training step of oneDNN's convolutions
    # runs 1.22x faster on this CPU than in NCHW (bench/results/vae.json)
    model = DepthVAE(h, w, latent_dim, channels, max_depth_mm).to(
        memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    n = len(train_frames)
    best: tuple[float, int, dict[str, torch.Tensor]] | None = None
    history: list[dict[str, float]] = []
    for epoch in range(1, epochs + 1):
        model.train()
        perm = torch.randperm(n, generator=gen).numpy()
        total = 0.0
        for i in range(0, n, batch_size):
            idx = perm[i:i + batch_size]
            x, mask = scale_depth(train_frames[idx], max_depth_mm)
            x = x.contiguous(memory_format=torch.channels_last)
            terms = model.loss(x, mask, model(x), beta)
            opt.zero_grad(set_to_none=True)
            terms.loss.backward()
            opt.step()
            total += terms.loss.item() * len(idx)
        metrics = {"train_loss": total / n}
        val = evaluate(model, val_frames, beta)
        if val:
            metrics.update(val_loss=val["loss"], val_recon_loss=val["recon_loss"],
                           val_kl=val["kl"])
            if best is None or val["loss"] < best[0]:
                best = (val["loss"], epoch, copy.deepcopy(model.state_dict()))
        history.append(metrics)
        if on_epoch is not None:
            on_epoch(epoch, metrics)
    if best is None:  # no validation frame: keep the last epoch
        epoch, val_loss, selection = epochs, math.nan, "last_epoch"
    else:
        val_loss, epoch, state = best
        model.load_state_dict(state)
        selection = "val_loss"
    # back to the default layout: checkpoints, latents and serving all see plain NCHW
    model = model.to(memory_format=torch.contiguous_format).eval()
    return FitResult(model, epoch, val_loss, selection, history)
