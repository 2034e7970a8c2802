"""Convolutional VAE of the downsampled depth frames (paper §III-B).

The paper uses the encoder of a pre-trained VAE ([24] of the paper, latent size 5) to turn
each depth image into the feature ``D = z``. Its exact architecture is not published, so
this is a small, CPU-friendly convolutional VAE of the same role:

- **Input scaling** (:func:`scale_depth`): a frame of uint16 millimetres (0 = invalid) is
  mapped per pixel to ``x = clip(1 - mm / max_depth_mm, 0.02, 1)`` for valid pixels (near =
  bright, so the person in front of the camera stands out from the far background; a valid
  pixel never maps to 0, even beyond ``max_depth_mm``) and to exactly ``x = 0`` for invalid
  pixels. The boolean mask of valid pixels travels with it.
- **Encoder**: three 4x4 stride-2 convolutions (``channels``, default 16/32/64, ReLU), then
  one linear layer each to ``mu`` and ``logvar`` (``latent_dim``, default 5).
- **Decoder**: the mirror image: linear layer, three 4x4 stride-2 transposed convolutions
  back to the input size (odd sizes are handled with ``output_size``), sigmoid output in
  (0, 1).
- **Loss** (:meth:`DepthVAE.loss`): the squared error summed over the *valid* pixels of a
  frame only (invalid pixels carry no depth, so the decoder is not asked to paint the
  holes), plus ``beta`` times the KL divergence of ``N(mu, sigma^2)`` from ``N(0, I)``
  summed over the latent dimensions; both terms are averaged over the frames of a batch
  (the usual per-sample ELBO, as in the Keras VAE the paper built on).

In training mode :meth:`DepthVAE.forward` samples ``z = mu + sigma * eps``; in eval mode it
decodes ``mu``, so validation and test losses are deterministic. The latent feature the
GRU reads is the mean ``mu`` (:meth:`DepthVAE.encode`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn

from hapticguide.models.checkpoints import load_weights, read_checkpoint

MIN_VALID = 0.02  # smallest value of a valid pixel: valid never collides with invalid (0)
DEFAULT_CHANNELS = (16, 32, 64)


def scale_depth(frames: np.ndarray | torch.Tensor,
                max_depth_mm: float) -> tuple[torch.Tensor, torch.Tensor]:
    """uint16 mm frames ``(N, H, W)`` (or ``(H, W)``) -> ``(x, mask)``, both ``(N, 1, H, W)``.

    ``x`` is float32: ``clip(1 - mm / max_depth_mm, 0.02, 1)`` where the pixel is valid
    (``mm > 0``), exactly 0 where it is invalid; ``mask`` is the boolean valid-pixel mask.
    """
    if max_depth_mm <= 0:
        raise ValueError(f"max_depth_mm must be > 0, got {max_depth_mm}")
    if isinstance(frames, torch.Tensor):
        mm = frames.detach().to(torch.float32)
    else:
        mm = torch.from_numpy(np.ascontiguousarray(frames, dtype=np.float32))
    if mm.ndim == 2:
        mm = mm[None]
    if mm.ndim == 4 and mm.shape[1] == 1:
        mm = mm[:, 0]
    if mm.ndim != 3:
        raise ValueError(f"depth frames must be (N, H, W), got shape {tuple(mm.shape)}")
    mask = mm > 0
    x = torch.clamp(1.0 - mm / float(max_depth_mm), MIN_VALID, 1.0)
    x = torch.where(mask, x, torch.zeros((), dtype=torch.float32))
    return x[:, None], mask[:, None]


class VAEOutput(NamedTuple):
    recon: torch.Tensor  # (N, 1, H, W) in (0, 1)
    mu: torch.Tensor  # (N, latent_dim)
    logvar: torch.Tensor  # (N, latent_dim)


class LossTerms(NamedTuple):
    loss: torch.Tensor  # recon + beta * kl, mean per frame
    recon: torch.Tensor  # masked squared error summed over valid pixels, mean per frame
    kl: torch.Tensor  # KL(q(z|x) || N(0, I)) summed over latent dims, mean per frame


def _down(n: int) -> int:
    """Output size of a 4x4, stride-2, padding-1 convolution."""
    return (n + 2 - 4) // 2 + 1


class DepthVAE(nn.Module):
    """Convolutional VAE of 1-channel depth frames ``(N, 1, height, width)``."""

    def __init__(self, height: int = 48, width: int = 64, latent_dim: int = 5,
                 channels: Sequence[int] = DEFAULT_CHANNELS, max_depth_mm: float = 4500.0):
        super().__init__()
        if len(channels) < 1:
            raise ValueError("need at least one convolution")
        self.height, self.width = int(height), int(width)
        self.latent_dim = int(latent_dim)
        self.channels = tuple(int(c) for c in channels)
        self.max_depth_mm = float(max_depth_mm)
        sizes = [(self.height, self.width)]
        for _ in self.channels:
            h, w = _down(sizes[-1][0]), _down(sizes[-1][1])
            if h < 1 or w < 1:
                raise ValueError(f"input {self.height}x{self.width} is too small for "
                                 f"{len(self.channels)} stride-2 convolutions")
            sizes.append((h, w))
        self._sizes = sizes  # spatial size before each conv and after the last
        enc, prev = [], 1
        for c in self.channels:
            enc += [nn.Conv2d(prev, c, 4, stride=2, padding=1), nn.ReLU()]
            prev = c
        self.encoder = nn.Sequential(*enc)
        flat = self.channels[-1] * sizes[-1][0] * sizes[-1][1]
        self.fc_mu = nn.Linear(flat, self.latent_dim)
        self.fc_logvar = nn.Linear(flat, self.latent_dim)
        self.fc_dec = nn.Linear(self.latent_dim, flat)
        outs = [*reversed(self.channels[:-1]), 1]
        self.deconvs = nn.ModuleList(
            nn.ConvTranspose2d(i, o, 4, stride=2, padding=1)
            for i, o in zip(reversed(self.channels), outs, strict=True))

    def config(self) -> dict[str, Any]:
        """Constructor arguments as plain Python types (stored in every checkpoint)."""
        return {"height": self.height, "width": self.width, "latent_dim": self.latent_dim,
                "channels": list(self.channels), "max_depth_mm": self.max_depth_mm}

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> DepthVAE:
        return cls(height=config["height"], width=config["width"],
                   latent_dim=config["latent_dim"], channels=config["channels"],
                   max_depth_mm=config["max_depth_mm"])

    def _check(self, x: torch.Tensor) -> None:
        if x.ndim != 4 or x.shape[1:] != (1, self.height, self.width):
            raise ValueError(f"expected input (N, 1, {self.height}, {self.width}), "
                             f"got {tuple(x.shape)}")

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Scaled frames ``(N, 1, H, W)`` -> ``(mu, logvar)``, each ``(N, latent_dim)``."""
        self._check(x)
        h = self.encoder(x).flatten(1)
        return self.fc_mu(h), self.fc_logvar(h)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Latents ``(N, latent_dim)`` -> reconstruction ``(N, 1, H, W)`` in (0, 1)."""
        h, w = self._sizes[-1]
        y = self.fc_dec(z).view(z.shape[0], self.channels[-1], h, w)
        n = len(self.deconvs)
        for i, deconv in enumerate(self.deconvs):
            size = self._sizes[n - 1 - i]
            y = deconv(y, output_size=[z.shape[0], deconv.out_channels, *size])
            y = torch.relu(y) if i < n - 1 else torch.sigmoid(y)
        return y

    def forward(self, x: torch.Tensor, sample: bool | None = None) -> VAEOutput:
        """Encode, draw ``z`` (training mode, or ``sample=True``) or take ``mu``, decode."""
        mu, logvar = self.encode(x)
        if self.training if sample is None else sample:
            z = mu + torch.exp(0.5 * logvar) * torch.randn_like(mu)
        else:
            z = mu
        return VAEOutput(self.decode(z), mu, logvar)

    @staticmethod
    def loss(x: torch.Tensor, mask: torch.Tensor, out: VAEOutput,
             beta: float = 1.0) -> LossTerms:
        """Masked reconstruction + ``beta`` * KL, both averaged over the frames.

        Pixels where ``mask`` is False (invalid depth) do not enter the loss at all, whatever
        the reconstruction there.
        """
        if x.shape[0] == 0:
            raise ValueError("loss of an empty batch")
        err = torch.where(mask, (out.recon - x) ** 2, torch.zeros((), dtype=x.dtype))
        recon = err.flatten(1).sum(1).mean()
        kl = (-0.5 * (1 + out.logvar - out.mu ** 2 - out.logvar.exp()).sum(1)).mean()
        return LossTerms(recon + beta * kl, recon, kl)


class LatentMeanEncoder(nn.Module):
    """Raw depth in mm ``(N, H, W)`` float32 -> latent mean ``(N, latent_dim)``.

    The form logged to MLflow: scaling included, so the model serves raw frames alone.
    """

    def __init__(self, vae: DepthVAE):
        super().__init__()
        self.vae = vae

    def forward(self, depth_mm: torch.Tensor) -> torch.Tensor:
        x, _ = scale_depth(depth_mm, self.vae.max_depth_mm)
        return self.vae.encode(x)[0]


@torch.inference_mode()
def encode_frames(model: DepthVAE, frames: np.ndarray, batch_size: int = 256) -> np.ndarray:
    """Latent means ``(N, latent_dim)`` float32 of uint16 mm frames ``(N, H, W)``, batched."""
    was_training = model.training
    model.eval()
    try:
        out = [model.encode(scale_depth(frames[i:i + batch_size], model.max_depth_mm)[0])[0]
               for i in range(0, len(frames), batch_size)]
    finally:
        model.train(was_training)
    if not out:
        return np.zeros((0, model.latent_dim), dtype=np.float32)
    return torch.cat(out).numpy().astype(np.float32, copy=False)


def load_vae(path: Path | str) -> tuple[DepthVAE, dict[str, Any]]:
    """Model (eval mode) and checkpoint dict of a file written by the ``vae`` stage."""
    ckpt = read_checkpoint(path, "hapticguide depth VAE", ("config", "state_dict"))
    model = DepthVAE.from_config(ckpt["config"])
    load_weights(model, ckpt, path, "VAE")
    return model.eval(), ckpt
