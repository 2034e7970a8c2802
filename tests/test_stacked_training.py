"""The stacked GRU engine: gradients equal autograd, and a stack equals its models trained
one by one (:func:`hapticguide.models.stacked_training.train_one`), step for step."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hapticguide.config import ParamsError, load_params, parse_params
from hapticguide.data.features import ModelData
from hapticguide.models import adam_kernel, gaussian_head, stacked_gru
from hapticguide.models import stacked_training as st
from hapticguide.models.gru import ResidualGRU
from hapticguide.models.regularization import Regularization

OBS, PRED, N_ROBOT = 8, 12, 5
CPU = torch.device("cpu")


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def windows(n: int, n_state: int, seed: int, noise: float = 0.0) -> ModelData:
    """A person state that drifts with the robot's deltas (learnable), plus noise."""
    rng = np.random.default_rng(seed)
    robot = rng.uniform(-1, 1, (n, OBS + PRED, N_ROBOT)).astype(np.float32)
    state = rng.uniform(-1, 1, (n, OBS, n_state)).astype(np.float32)
    drift = 0.05 * np.cumsum(robot[:, OBS - 1:-1, :3], axis=1)
    target = state[:, -1:, :3] + drift + noise * rng.standard_normal((n, PRED, 3))
    return ModelData(robot, state, target.astype(np.float32))


def time_major(a: torch.Tensor) -> torch.Tensor:
    """``(M, B, steps, F)`` -> the engine's ``(steps, M, F, B)``."""
    return a.permute(2, 0, 3, 1).contiguous()


@pytest.mark.parametrize(("n_state", "dropout"), [(3, False), (5, False), (10, False),
                                                  (5, True)])
def test_stacked_gradients_equal_autograd_model_by_model(n_state: int, dropout: bool) -> None:
    torch.manual_seed(n_state)
    m, b, hidden = 3, 7, 16
    models = [ResidualGRU(N_ROBOT, n_state, hidden) for _ in range(m)]
    for net in models:  # larger weights: saturated gates, a stronger test of the backward
        for p in net.parameters():
            p.data.mul_(3)
    w = {k: torch.stack([net.state_dict()[k] for net in models]) for k in stacked_gru.NAMES}
    robot, state = torch.randn(m, b, OBS + PRED, N_ROBOT), torch.randn(m, b, OBS, n_state)
    target = torch.randn(m, b, PRED, 3)
    mask = torch.ones(m, b)
    mask[1, 4:] = 0  # model 1's batch is padded: 4 real rows
    # between-cell dropout: a different mask per model, window and step (p = 0.4)
    keep = ((torch.rand(m, b, OBS + PRED - 1, hidden) > 0.4).float() / 0.6 if dropout
            else None)
    loss, grads = stacked_gru.loss_and_grads(
        w, time_major(robot), time_major(state), time_major(target), mask,
        h1_keep=None if keep is None else time_major(keep))
    for i, net in enumerate(models):
        n = int(mask[i].sum())
        out = net(robot[i, :n], state[i, :n], PRED, None if keep is None else keep[i, :n])
        ref = torch.mean((out[..., :3] - target[i, :n]) ** 2)
        ref.backward()
        assert float(loss[i]) == pytest.approx(float(ref.detach()), rel=1e-5)
        for name, p in net.named_parameters():
            torch.testing.assert_close(grads[name][i], p.grad, rtol=1e-4,
                                       atol=1e-5 * float(p.grad.abs().max()))


@pytest.mark.parametrize("n_state", [3, 5])
def test_gaussian_head_gradients_equal_autograd_model_by_model(n_state: int) -> None:
    """The NLL of the Gaussian head (mean and spread) through the hand-written backward
    equals autograd on the module, spread head weights included."""
    torch.manual_seed(10 + n_state)
    m, b, hidden = 3, 6, 16
    models = [ResidualGRU(N_ROBOT, n_state, hidden, gaussian=True) for _ in range(m)]
    names = stacked_gru.names(models[0].state_dict())
    assert names[-2:] == stacked_gru.SPREAD_NAMES
    w = {k: torch.stack([net.state_dict()[k] for net in models]) for k in names}
    robot, state = torch.randn(m, b, OBS + PRED, N_ROBOT), torch.randn(m, b, OBS, n_state)
    target = torch.randn(m, b, PRED, 3)
    mask = torch.ones(m, b)
    mask[2, 3:] = 0
    loss, grads = stacked_gru.loss_and_grads(w, time_major(robot), time_major(state),
                                             time_major(target), mask)
    assert set(grads) == set(names)
    for i, net in enumerate(models):
        n = int(mask[i].sum())
        out, spread = net.predict(robot[i, :n], state[i, :n], PRED)
        ref = torch.mean(gaussian_head.nll(out[..., :3], spread, target[i, :n]))
        ref.backward()
        assert float(loss[i]) == pytest.approx(float(ref.detach()), rel=1e-5)
        for name, p in net.named_parameters():
            torch.testing.assert_close(grads[name][i], p.grad, rtol=1e-4,
                                       atol=1e-5 * float(p.grad.abs().max()))


def test_gaussian_nll_is_the_density_of_a_correlated_normal() -> None:
    """The head's NLL equals torch.distributions' negative log-density: a bivariate normal
    with the head's sigma_x, sigma_y, rho plus a normal yaw term."""
    g = torch.Generator().manual_seed(3)
    mean, target = torch.randn(50, 3, generator=g), torch.randn(50, 3, generator=g)
    spread = torch.randn(50, 4, generator=g)
    sx, sy, st = spread[:, 0].exp(), spread[:, 1].exp(), spread[:, 3].exp()
    rho = gaussian_head.RHO_MAX * torch.tanh(spread[:, 2])
    cov = torch.stack([torch.stack([sx * sx, rho * sx * sy], -1),
                       torch.stack([rho * sx * sy, sy * sy], -1)], -2).double()
    dist = torch.distributions.MultivariateNormal(mean[:, :2].double(), cov)
    yaw = torch.distributions.Normal(mean[:, 2].double(), st.double())
    ref = -(dist.log_prob(target[:, :2].double()) + yaw.log_prob(target[:, 2].double()))
    torch.testing.assert_close(gaussian_head.nll(mean, spread, target).double(), ref,
                               rtol=1e-5, atol=1e-5)
    cov_np, yaw_sd = gaussian_head.physical(spread.numpy(), np.array([2.0, 3.0, 0.5]))
    np.testing.assert_allclose(cov_np, cov.numpy() * np.array([[4.0, 6.0], [6.0, 9.0]]),
                               rtol=1e-5)
    np.testing.assert_allclose(yaw_sd, 0.5 * st.numpy(), rtol=1e-6)
    with pytest.raises(ValueError, match="1 of 50 predicted spreads are not finite"):
        gaussian_head.physical(np.where(np.arange(50)[:, None] == 7, np.nan, spread.numpy()),
                               np.ones(3))


def test_a_gaussian_stack_equals_its_models_trained_one_by_one() -> None:
    """NLL training (the Gaussian head) in a stack equals the one-model reference, and a
    seed starts both kinds of model from the same GRU and mean head."""
    s = settings(max_epochs=5, patience=2, gaussian=True)
    js = [st.Job(41 + i, windows(30 + 11 * i, 5, 60 + i, noise=0.05), windows(10, 5, 70 + i),
                 reg=Regularization(state_noise=(0.1,) * 5) if i else Regularization())
          for i in range(3)]
    stacked = st.train_stack(js, s, CPU)
    for job, a in zip(js, stacked, strict=True):
        assert a.state_dict["spread.weight"].shape == (gaussian_head.SPREAD, s.hidden)
        assert_same_training(a, st.train_one(job, s, CPU))
    point = st.initial_weights(N_ROBOT, 5, s.hidden, 41).state_dict()
    gauss = st.initial_weights(N_ROBOT, 5, s.hidden, 41, gaussian=True).state_dict()
    assert all(torch.equal(point[k], gauss[k]) for k in point)


def test_stacked_forward_equals_the_module() -> None:
    torch.manual_seed(1)
    models = [ResidualGRU(N_ROBOT, 5, 8) for _ in range(2)]
    w = {k: torch.stack([net.state_dict()[k] for net in models]) for k in stacked_gru.NAMES}
    robot, state = torch.randn(2, 6, OBS + PRED, N_ROBOT), torch.randn(2, 6, OBS, 5)
    out, _ = stacked_gru.forward(w, time_major(robot), time_major(state), PRED)
    with torch.no_grad():
        for i, net in enumerate(models):
            torch.testing.assert_close(out[:, i].permute(2, 0, 1), net(robot[i], state[i], PRED),
                                       rtol=1e-5, atol=1e-6)


def test_fused_cpu_gate_kernels_equal_the_torch_operators() -> None:
    """The compiled CPU gate math (approximate tanh/sigmoid) and the PyTorch operators the
    CUDA path runs agree, forward and backward, on saturated and ordinary gates."""
    g = torch.Generator().manual_seed(0)
    m, hid, steps, b = 3, 8, 4, 5
    gi, gh = (4 * torch.randn(m, 3 * hid, b, generator=g) for _ in range(2))
    bi, bh = (torch.randn(m, 3 * hid, generator=g) for _ in range(2))
    h, dh = (torch.randn(m, hid, b, generator=g) for _ in range(2))
    outs = []
    for dev in ("cpu", "cuda"):  # on this CPU: the compiled loops, then the CUDA operators
        view, cell, cell_backward = (stacked_gru.gate_kernels(CPU) if dev == "cpu" else
                                     ((lambda a: a), stacked_gru._cell_torch,
                                      stacked_gru._cell_backward_torch))
        out, n, ghn, carry = (torch.empty(m, hid, b) for _ in range(4))
        rz = torch.empty(m, 2 * hid, b)
        dgi, dgh = torch.zeros(m, 3 * hid, steps, b), torch.zeros(m, 3 * hid, steps, b)
        cell(*(view(a) for a in (gi, bi, gh, bh, h, out, rz, n, ghn)))
        cell_backward(*(view(a) for a in (dh, h, rz, n, ghn, dgi, dgh)), 2, view(carry))
        outs.append((out, rz, n, ghn, dgi, dgh, carry))
    for fused, ops in zip(*outs, strict=True):
        torch.testing.assert_close(fused, ops, rtol=1e-5, atol=1e-6)


def test_compiled_adam_step_equals_the_torch_operators() -> None:
    """The CPU's fused clip + Adam loop and the operators CUDA runs agree; a model whose
    norm is under the clip is not scaled, and a model sitting out does not move."""
    g = torch.Generator().manual_seed(3)
    grad = torch.randn(3, 50, generator=g)
    grad[1] *= 1e-3  # under the clip
    grad[2] = 0.0  # sitting out: no rows, so no gradient
    m0, v0 = torch.randn(3, 50, generator=g), torch.rand(3, 50, generator=g)
    active = torch.tensor([1.0, 1.0, 0.0])
    args = {"clip": 0.5, "clip_eps": 1e-6, "b1_weight": 0.1 * active, "b2": 0.999,
            "b2_keep": 1 - 0.001 * active, "bc2_sqrt": torch.tensor([0.05, 0.1, 0.2]),
            "step_size": torch.tensor([1e-2, 3e-3, 0.0]) * active, "eps": 1e-8}
    outs = []
    for step in (adam_kernel.clip_adam_step, adam_kernel.clip_adam_torch):
        m, v, update = m0.clone(), v0.clone(), torch.empty(3, 50)
        step(grad.clone(), m, v, update=update, **args)
        outs.append((m, v, update))
    for fused, ops in zip(*outs, strict=True):
        torch.testing.assert_close(fused, ops, rtol=1e-5, atol=1e-7)
    m, v, update = outs[0]
    torch.testing.assert_close(m[1], m0[1] + 0.1 * (grad[1] - m0[1]))  # unclipped
    assert torch.equal(m[2], m0[2]) and torch.equal(v[2], v0[2])
    assert not update[2].any()


def settings(**kw) -> st.Settings:
    base = {"hidden": 16, "lr": 3e-3, "batch_size": 32, "grad_clip": 0.5, "max_epochs": 14,
            "patience": 4, "lr_factor": 0.5, "lr_patience": 1}
    return st.Settings(**{**base, **kw})


def jobs() -> list[st.Job]:
    """Models of different data sizes (different steps per epoch), one that stops early
    (noise-only targets on tiny validation data), clipping active (``grad_clip`` 0.5)."""
    return [st.Job(11, windows(70, 3, 1), windows(20, 3, 2)),
            st.Job(12, windows(45, 3, 3), windows(33, 3, 4)),
            st.Job(13, windows(90, 3, 5, noise=0.5), windows(6, 3, 6, noise=0.5)),
            st.Job(14, windows(33, 3, 7), windows(10, 3, 8))]


def assert_same_training(a: st.Trained, b: st.Trained) -> None:
    assert (a.best_epoch, a.stop_epoch, a.stopped_by) == (b.best_epoch, b.stop_epoch,
                                                         b.stopped_by)
    np.testing.assert_allclose(a.val_loss, b.val_loss, rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(a.train_loss, b.train_loss, rtol=1e-4, atol=1e-7)
    for k in a.state_dict:
        torch.testing.assert_close(a.state_dict[k], b.state_dict[k], rtol=1e-3, atol=1e-4)


def test_a_stack_equals_its_models_trained_one_by_one() -> None:
    s = settings()
    stacked = st.train_stack(jobs(), s, CPU)
    alone = [st.train_one(job, s, CPU) for job in jobs()]
    for a, b in zip(stacked, alone, strict=True):
        assert_same_training(a, b)
    # the scenario exercises what it claims: an early stop (the stack shrinks) and a cap
    assert {t.stopped_by for t in stacked} == {"patience", "max_epochs"}
    early = [t for t in stacked if t.stopped_by == "patience"]
    assert all(t.stop_epoch - t.best_epoch == s.patience for t in early)
    assert all(t.stop_epoch + 1 == len(t.val_loss) for t in stacked)


def test_a_stack_of_variants_with_regularization_equals_its_models_alone() -> None:
    """Models of different inputs (R, R+H, R+D and R+H+D widths placed in one 10-column
    state) with their own weight decay, dropout, input dropout and noise: each equals the
    model trained alone with the same regularization, draws included."""
    s = settings(max_epochs=6, patience=3)
    layout = {3: (0, 1, 2), 5: (0, 1, 2, 3, 4), 8: (0, 1, 2, 5, 6, 7, 8, 9),
              10: tuple(range(10))}
    regs = [Regularization(weight_decay=0.05),
            Regularization(dropout=0.3, state_noise=(0.0, 0.0, 0.0, 0.2, 0.1)),
            Regularization(state_dropout=(0.0, 0.0, 0.0) + (0.25,) * 5, weight_decay=0.01),
            Regularization()]
    mixed = [st.Job(31 + i, windows(40 + 9 * i, n, 40 + i), windows(12, n, 50 + i), reg=r,
                    columns=layout[n])
             for i, (n, r) in enumerate(zip((3, 5, 8, 10), regs, strict=True))]
    stacked = st.train_stack(mixed, s, CPU)
    for job, a in zip(mixed, stacked, strict=True):
        assert a.state_dict["cell1.weight_ih"].shape[1] == N_ROBOT + job.train.state.shape[-1]
        assert_same_training(a, st.train_one(job, s, CPU))
    # regularization changes the training: without it, the first three differ
    plain = st.train_stack([st.Job(j.seed, j.train, j.val, columns=j.columns) for j in mixed],
                           s, CPU)
    assert all(a.val_loss != b.val_loss for a, b in zip(stacked[:3], plain[:3], strict=True))
    assert stacked[3].val_loss == pytest.approx(plain[3].val_loss, rel=1e-5)


@pytest.mark.parametrize(("kw", "message"), [
    ({"dropout": 1.0}, "dropout"), ({"state_dropout": (0.0, -0.1)}, "state_dropout"),
    ({"weight_decay": -1.0}, "weight_decay"), ({"state_noise": (-0.1,)}, "state_noise")])
def test_bad_regularization_is_refused(kw: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        Regularization(**kw)


def test_a_job_whose_columns_do_not_fit_is_refused() -> None:
    with pytest.raises(ValueError, match="columns"):
        st.Stack([st.Job(1, windows(5, 5, 1), windows(5, 5, 2), columns=(0, 1, 2, 3))],
                 settings(), CPU)


def test_a_shorter_patience_is_read_exactly_off_a_longer_ones_history() -> None:
    """with_patience(history, p) is what training with patience p gives: the same
    trajectory (the learning-rate rule reads only validation losses), stopped sooner; in a
    stack, to the rounding of products whose stack shrinks at other epochs."""
    long = st.train_stack(jobs(), settings(patience=6, max_epochs=20, lr_patience=1), CPU)
    short = st.train_stack(jobs(), settings(patience=2, max_epochs=20, lr_patience=1), CPU)
    assert any(a.stop_epoch > b.stop_epoch for a, b in zip(long, short, strict=True))
    for a, b in zip(long, short, strict=True):
        loss, epochs = st.with_patience(a.val_loss, 2)
        assert epochs == b.stop_epoch + 1 and loss == pytest.approx(b.best_val_loss, rel=1e-5)
        assert st.with_patience(a.val_loss, 6) == (a.best_val_loss, a.stop_epoch + 1)


def test_learning_rate_plateau_rule_follows_torch_reduce_lr_on_plateau() -> None:
    """With a noisy model the plateau rule fires; the stack still equals torch's scheduler."""
    s = settings(lr_patience=0, patience=6, max_epochs=10)
    job = st.Job(21, windows(40, 3, 9, noise=1.0), windows(8, 3, 10, noise=1.0))
    stop = st._Stopping(s)
    for epoch, v in enumerate([1.0, 0.9, 0.95, 0.8, 0.85, 0.86]):
        stop.update(epoch, 0.0, v, dict)
    assert stop.lr == pytest.approx(s.lr * 0.5 ** 3)  # halved after each bad epoch
    assert_same_training(st.train_stack([job], s, CPU)[0], st.train_one(job, s, CPU))


def test_best_epoch_weights_are_kept(monkeypatch: pytest.MonkeyPatch) -> None:
    scripted = iter([3.0, 1.0, 2.0])
    kept = []
    real = st.Stack.val_loss

    def fake(self, chunk: int = st.VAL_CHUNK):
        kept.append({k: v[0].clone() for k, v in self.w.items()})
        real(self, chunk)
        return torch.tensor([next(scripted)], dtype=torch.float64)

    monkeypatch.setattr(st.Stack, "val_loss", fake)
    (t,) = st.train_stack(jobs()[:1], settings(max_epochs=3, patience=3), CPU)
    assert (t.best_epoch, t.best_val_loss, t.stopped_by) == (1, 1.0, "max_epochs")
    assert all(torch.equal(t.state_dict[k], kept[1][k]) for k in kept[1])
    assert not all(torch.equal(t.state_dict[k], kept[2][k]) for k in kept[2])


def test_a_stack_too_large_for_memory_is_split_not_dropped(
        monkeypatch: pytest.MonkeyPatch) -> None:
    s = settings(max_epochs=3, patience=3)
    whole = st.train_stack(jobs(), s, CPU)
    need = max(st.bytes_per_model(j, s.batch_size, s.hidden) for j in jobs())
    monkeypatch.setattr(st, "free_bytes", lambda dev: 2 * need * 2 + 1)  # room for two
    messages: list[str] = []
    split = st.train_stack(jobs(), s, CPU, notify=messages.append)
    assert len(split) == len(whole) == 4
    assert len(messages) == 1 and "2 consecutive stacks of at most 2" in messages[0]
    for a, b in zip(split, whole, strict=True):
        assert_same_training(a, b)


def test_a_stack_starts_every_model_from_its_given_weights_across_a_split(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """``start`` (the warm-start experiment of reports/experiments/frozen_head): at lr 0
    the kept weights are each job's own start, also when memory splits the stack."""
    s = settings(max_epochs=1, patience=1, lr=0.0)
    starts = [st.initial_weights(N_ROBOT, 3, s.hidden, 100 + i).state_dict() for i in range(4)]
    need = max(st.bytes_per_model(j, s.batch_size, s.hidden) for j in jobs())
    monkeypatch.setattr(st, "free_bytes", lambda dev: 2 * need * 2 + 1)  # room for two
    out = st.train_stack(jobs(), s, CPU, notify=lambda _: None, start=starts)
    for trained, start in zip(out, starts, strict=True):
        assert all(torch.equal(trained.state_dict[k], start[k]) for k in start)
    assert not torch.equal(out[0].state_dict["head.weight"], out[1].state_dict["head.weight"])


def test_same_seed_same_result_other_seed_other_result() -> None:
    s = settings(max_epochs=2, patience=2)
    first, again = (st.train_stack(jobs()[:2], s, CPU) for _ in range(2))
    for a, b in zip(first, again, strict=True):
        assert a.val_loss == b.val_loss
        assert all(torch.equal(a.state_dict[k], b.state_dict[k]) for k in a.state_dict)
    other = st.train_stack([st.Job(99, jobs()[0].train, jobs()[0].val)], s, CPU)[0]
    assert other.val_loss != first[0].val_loss


# --- parameters ---------------------------------------------------------------------------


def train_params(**override) -> dict:
    data = load_params().model_dump()
    data["train"].update(override)
    return data


@pytest.mark.parametrize(("override", "message"), [
    ({"seeds": []}, "train.seeds"),
    ({"seeds": 0}, "train.seeds"),
    ({"seeds": [1, -2]}, "train.seeds"),
    ({"seeds": [3, 3]}, "lists a seed twice"),
    ({"patience": 0}, "train.patience"),
    ({"patience": 30, "max_epochs": 20}, "must not exceed train.max_epochs"),
    ({"lr_factor": 1.5}, "train.lr_factor"),
])
def test_bad_training_params_name_the_key(override: dict, message: str) -> None:
    with pytest.raises(ParamsError, match=message):
        parse_params(train_params(**override))


def test_seeds_as_a_count_or_a_list() -> None:
    assert parse_params(train_params(seeds=3)).train.seed_list == [1, 2, 3]
    assert parse_params(train_params(seeds=[7, 2])).train.seed_list == [7, 2]


def test_the_gate_kernels_keep_torchs_thread_count() -> None:
    """Launching numba's OpenMP layer resets the process's OpenMP thread count: a stage
    set to one thread must stay on one, in PyTorch and in the kernels (a fresh process,
    since the layer launches once)."""
    import os
    import subprocess
    import sys

    code = ("import torch; torch.set_num_threads(1); import numba; "
            "from hapticguide.models import gru_gates; gru_gates.use_torch_threads(); "
            "print(torch.get_num_threads(), numba.get_num_threads())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env={**os.environ, "NUMBA_NUM_THREADS": "2"})
    assert out.stdout.split() == ["1", "1"]
