"""The Gaussian head fitted on a frozen point model (:mod:`hapticguide.models.frozen_head`):
its mean is the point model's, its fit beats an untrained head on validation, it is
deterministic, and it recovers a known spread."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from test_stacked_training import N_ROBOT, PRED, windows

from hapticguide.data.features import ModelData
from hapticguide.models import frozen_head as fh
from hapticguide.models import gaussian_head
from hapticguide.models.gru import ResidualGRU
from hapticguide.models.stacked_training import batch_loss

CPU = torch.device("cpu")
HIDDEN = 16
FAST = fh.HeadFit(lr=0.05, max_steps=150, patience=20)


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    """Tiny products: one thread (the conftest restores the count)."""
    torch.set_num_threads(1)


def point_state(n_state: int, seed: int) -> dict[str, torch.Tensor]:
    torch.manual_seed(seed)
    return ResidualGRU(N_ROBOT, n_state, HIDDEN).state_dict()


def gaussian_model(state_dict: dict[str, torch.Tensor], n_state: int) -> ResidualGRU:
    model = ResidualGRU(N_ROBOT, n_state, HIDDEN, gaussian=True)
    model.load_state_dict(state_dict)
    return model.eval()


def with_noise(sd: dict[str, torch.Tensor], d: ModelData, sd_true: tuple[float, ...],
               rho: float, seed: int) -> ModelData:
    """``d`` whose targets are the point model's own mean plus Gaussian noise of SDs
    ``sd_true`` (x, y, yaw) and x-y correlation ``rho``: a spread the head must find."""
    _, mean = fh.hidden_states(sd, d, CPU)
    z = np.random.default_rng(seed).standard_normal((*d.target.shape[:2], 3))
    noise = np.stack([z[..., 0], rho * z[..., 0] + math.sqrt(1 - rho * rho) * z[..., 1],
                      z[..., 2]], -1) * np.asarray(sd_true)
    return ModelData(d.robot, d.state, (mean.numpy() + noise).astype(np.float32))


@pytest.fixture(scope="module")
def two_models() -> tuple[list[dict[str, torch.Tensor]], list[tuple[ModelData, ModelData]]]:
    """Two point models of different state widths (R+H-like 5, R-like 3) and windows."""
    states = [point_state(5, 1), point_state(3, 2)]
    data = [(windows(60, 5, 10, noise=0.05), windows(30, 5, 11, noise=0.05)),
            (windows(40, 3, 12, noise=0.05), windows(25, 3, 13, noise=0.05))]
    return states, data


def test_mean_path_is_the_point_models_exactly(two_models) -> None:
    states, data = two_models
    for (sd, (_, val)), t in zip(zip(states, data, strict=True),
                                 fh.fit_frozen_heads(states, data, FAST), strict=True):
        assert set(t.state_dict) == {*sd, "spread.weight", "spread.bias"}
        assert all(torch.equal(t.state_dict[k], v) for k, v in sd.items())
        n_state = val.state.shape[-1]
        robot, state = torch.from_numpy(val.robot), torch.from_numpy(val.state)
        with torch.inference_mode():
            point = fh.point_model(sd, val)(robot, state, PRED)
            mean, spread = gaussian_model(t.state_dict, n_state).predict(robot, state, PRED)
        assert torch.equal(mean, point)
        assert spread.shape == (len(val), PRED, gaussian_head.SPREAD)


def test_fitted_head_beats_an_untrained_one_on_validation(two_models) -> None:
    states, data = two_models
    for (sd, (_, val)), t in zip(zip(states, data, strict=True),
                                 fh.fit_frozen_heads(states, data, FAST), strict=True):
        n_state = val.state.shape[-1]
        torch.manual_seed(0)
        untrained = ResidualGRU(N_ROBOT, n_state, HIDDEN, gaussian=True)  # default init
        untrained.load_state_dict(sd, strict=False)
        with torch.inference_mode():
            fitted = float(batch_loss(gaussian_model(t.state_dict, n_state), val, slice(None),
                                      CPU))
            before = float(batch_loss(untrained.eval(), val, slice(None), CPU))
        assert fitted == pytest.approx(t.best_val_loss, abs=1e-5)  # the loss it reports
        assert fitted < before
        assert t.best_val_loss == min(t.val_loss) <= t.val_loss[0]  # never worse than step 0
        assert len(t.train_loss) == len(t.val_loss) == t.stop_epoch + 1


def test_fit_is_deterministic_and_each_model_its_own(two_models) -> None:
    """Reruns are bit-identical, and a model's head does not depend on the others fitted
    with it."""
    states, data = two_models
    a, b = fh.fit_frozen_heads(states, data, FAST), fh.fit_frozen_heads(states, data, FAST)
    alone = fh.fit_frozen_heads(states[1:], data[1:], FAST)
    for x, y in (*zip(a, b, strict=True), (a[1], alone[0])):
        assert all(torch.equal(x.state_dict[k], y.state_dict[k]) for k in x.state_dict)
        assert (x.val_loss, x.train_loss, x.best_epoch) == (y.val_loss, y.train_loss,
                                                            y.best_epoch)


def test_recovers_a_constant_spread_about_the_point_mean() -> None:
    """Targets = the point model's mean + noise of known SDs and correlation: the fitted
    head's SDs and correlation are the true ones, to the sampling error."""
    sd, truth, rho = point_state(5, 3), (0.05, 0.1, 0.02), 0.4
    data = [(with_noise(sd, windows(300, 5, 20), truth, rho, 1),
             with_noise(sd, windows(150, 5, 21), truth, rho, 2))]
    t = fh.fit_frozen_heads([sd], data, fh.HeadFit(lr=0.02, max_steps=300, patience=30))[0]
    _, spread = gaussian_model(t.state_dict, 5).predict(
        torch.from_numpy(data[0][1].robot), torch.from_numpy(data[0][1].state), PRED)
    s = spread.detach().mean(dim=(0, 1))
    np.testing.assert_allclose(s[[0, 1, 3]].exp().numpy(), truth, rtol=0.05)
    assert float(gaussian_head.RHO_MAX * torch.tanh(s[2])) == pytest.approx(rho, abs=0.05)


def test_recovers_a_spread_that_depends_on_the_hidden_state() -> None:
    """Rows whose log SDs are linear in the features (heteroscedastic): the fitted layer's
    weights are the true ones, and its validation NLL is below the constant head's."""
    gen = torch.Generator().manual_seed(5)
    w_true = torch.tensor([[0.8, 0.0, 0.0, 0.0], [0.0, -0.6, 0.0, 0.0],
                           [0.0, 0.0, 0.0, 0.5], [0.0, 0.0, 0.0, 0.0]])  # (hidden, 4)
    b_true = torch.tensor([-2.0, -1.5, 0.3, -3.0])

    def rows(n: int) -> fh.Rows:
        x = torch.rand(n, 4, generator=gen) * 2 - 1
        s = x @ w_true + b_true
        rho = gaussian_head.RHO_MAX * torch.tanh(s[:, 2])
        z = torch.randn(n, 3, generator=gen)
        r = torch.stack([z[:, 0], rho * z[:, 0] + (1 - rho * rho).sqrt() * z[:, 1], z[:, 2]],
                        -1) * s[:, [0, 1, 3]].exp()
        return fh.Rows(x, torch.zeros_like(r), r)

    t = fh.fit_spread(rows(20000), rows(5000), fh.HeadFit(lr=0.02, max_steps=1500,
                                                          patience=100))
    torch.testing.assert_close(t.state_dict["spread.weight"], w_true.T, atol=0.05, rtol=0)
    torch.testing.assert_close(t.state_dict["spread.bias"], b_true, atol=0.05, rtol=0)
    assert t.best_val_loss < t.val_loss[0] - 0.05
