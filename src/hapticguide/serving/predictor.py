"""Streaming use of a trained model: feed 4 Hz ticks as they arrive, get 3 s predictions.

Raw messages become ticks through :class:`hapticguide.serving.live_sync.LiveSync` (the sync
stage's resampling, message by message); recorded sessions through
:func:`hapticguide.serving.replay.ticks_of` on a synced table.

A :class:`Predictor` holds the last ``obs_steps + 1`` ticks of one stream. Once it has them,
:meth:`Predictor.predict` returns the person's pose on the next ``pred_steps`` ticks, in the
robot frame of each future tick and in the world, from the robot's *planned* motion over
those ticks (the paper's model decodes with the known robot data; on a robot that is its
planner's output, in a replay the recorded robot motion). Features, normalization and the
world transform are the training code's own (:func:`hapticguide.data.features.robot_features`,
:func:`~hapticguide.data.features.person_features`, the checkpoint's
:class:`~hapticguide.data.normalize.MinMaxNormalizer`, :func:`hapticguide.geometry.compose`); the
network runs as :class:`~hapticguide.models.gru_kernel.GRUKernel`, the compiled form of the
same weights.

Why ``obs_steps + 1`` ticks: R of the first observed tick is the robot's pose change since
the tick before it, exactly as in the training windows (which keep robot history ticks), so
the first prediction comes on the 9th contiguous tick.

Degraded mode (documented, counted, never silent): a tick that cannot extend the history
empties it, and no prediction is made until ``obs_steps + 1`` good contiguous ticks have
arrived. A stream *break* keeps the tick as the first of a new history
(:attr:`Predictor.breaks`):

* ``gap``: the stream stalled, the tick is more than half a period late (no interpolation
  across it: training windows never span a gap either);
* ``clock jump``: the tick is not later than the previous one.

A *rejected* tick is dropped as well (:attr:`Predictor.rejected`):

* ``non-finite``: a NaN/inf pose, wheel speed or value of a vector modality (haptic);
* ``missing <label>`` (``missing haptic`` / ``missing depth``): the model reads a modality
  the tick lacks.

The modalities a model reads are its checkpoint's state groups after ``P``
(``config.groups``), looked up in :mod:`hapticguide.registry`: a vector modality's
values (:attr:`Tick.vectors`) are its group's features, the frame modality's image
(:attr:`Tick.frame`) is encoded by the VAE into its group's latents.

A model that needs depth latents without a VAE to compute them is refused when the
predictor is built, and a robot plan of the wrong length or with NaN raises ``ValueError``.
"""

from __future__ import annotations

import time
from collections import Counter, OrderedDict, deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hapticguide import registry
from hapticguide.data.features import ModelData, model_state, person_features, robot_features
from hapticguide.data.normalize import MinMaxNormalizer
from hapticguide.geometry import compose, rotate_covariance
from hapticguide.models.gaussian_head import physical
from hapticguide.models.gru import GRUConfig, ResidualGRU, load_gru
from hapticguide.models.gru_kernel import GRUKernel
from hapticguide.models.vae import encode_frames, load_vae
from hapticguide.serving.depth_kernels import EncoderKernel
from hapticguide.serving.ticks import Tick

#: a tick more than this many periods after the previous one is a gap
GAP_PERIODS = 1.5
#: problems after which the tick itself is good and starts a new history
_RESTARTS = ("gap", "clock jump")
#: frames whose latents :meth:`Predictor.latent` keeps: a tick's frame is pushed up to
#: ``pred_steps`` ticks after it arrived (the recorded plan), a few frames per tick
LATENT_CACHE = 256


@dataclass(frozen=True)
class RobotPlan:
    """The robot's motion over the ``pred_steps`` ticks after the last observed one."""

    robot: np.ndarray  # (pred, 3) world x, y, yaw
    wheels: np.ndarray  # (pred, 2) v_l, v_r


@dataclass(frozen=True)
class Prediction:
    """The person's predicted poses on the ``pred_steps`` ticks after ``t_ns``."""

    t_ns: int  # the last observed tick
    future_t_ns: np.ndarray  # (pred,) int64
    robot_frame: np.ndarray  # (pred, 3) x, y, yaw in the robot frame of each future tick
    world: np.ndarray  # (pred, 3) world x, y, yaw
    #: a Gaussian-head model's spread (else ``None``): the world position covariance
    #: ``(pred, 2, 2)`` [m²] and the heading SD ``(pred,)`` [rad], as the model predicts
    #: them (the conformal factor of its fold is in the prediction files, not here)
    cov: np.ndarray | None = None
    yaw_sd: np.ndarray | None = None


class Predictor:
    """A trained residual GRU served on a stream of ticks (module docstring)."""

    @property
    def gaussian(self) -> bool:
        """Whether the model has the Gaussian head (its predictions carry ``cov``)."""
        return self.kernel.gaussian

    def __init__(self, net: ResidualGRU, config: GRUConfig, normalizer: MinMaxNormalizer,
                 vae=None):
        self.net, self.config, self.norm = net.eval(), config, normalizer
        self.kernel = GRUKernel.from_model(net)
        self.groups: tuple[str, ...] = config.groups
        self.obs, self.pred = config.obs_steps, config.pred_steps
        self.tick_hz = float(config.tick_hz)
        self.tick_ns = round(1e9 / self.tick_hz)
        unknown = [g for g in self.groups if g not in registry.groups()]
        if unknown:
            raise ValueError(f"model {config.modality} reads the state groups {unknown}, which "
                             f"no declared modality provides (hapticguide.registry: "
                             f"{list(registry.groups())})")
        #: the vector modalities the model reads (haptic), in state-input order
        self.vectors = tuple(m for m in registry.vector_modalities() if m.letter in self.groups)
        frames = registry.frame_modality()
        #: the frame modality the model reads (depth), if any
        self.frames = frames if frames is not None and frames.letter in self.groups else None
        if self.frames is not None and vae is None:
            raise ValueError(f"model {config.modality} reads {self.frames.label} latents: "
                             "pass the fold's VAE checkpoint (models/vae/<protocol>/fold-<k>.pt)")
        self.vae = vae if self.frames is not None else None
        #: the VAE's encoder compiled for one frame (:mod:`hapticguide.serving.depth_kernels`)
        self.encoder = EncoderKernel.from_model(vae) if self.vae is not None else None
        self._ticks: deque[tuple[Tick, np.ndarray | None]] = deque(maxlen=self.obs + 1)
        #: id(frame) -> (frame, latent), oldest first (:meth:`latent`)
        self._latents: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self.breaks: Counter[str] = Counter()  # gap / clock jump -> count (history restarted)
        self.rejected: Counter[str] = Counter()  # unusable ticks by reason (dropped)

    @classmethod
    def load(cls, model: Path | str, vae: Path | str | None = None) -> Predictor:
        """From a GRU checkpoint (``models/gru/...pt``) or the MLflow model a fold run logged.

        ``runs:/<run_id>/model`` and ``models:/<name>@champion`` (the registry,
        :mod:`hapticguide.pipeline.model_registry`) work as well as a local path (see
        :func:`local_checkpoint`).
        """

        model_path = local_checkpoint(model)
        vae_path = local_checkpoint(vae) if vae is not None else None
        net, config, norm = load_gru(model_path)
        vae_model = load_vae(vae_path)[0] if vae_path is not None else None
        return cls(net, config, norm, vae_model)

    @property
    def ready(self) -> bool:
        """Whether the history holds enough contiguous ticks for :meth:`predict`."""
        return len(self._ticks) == self.obs + 1

    def push(self, tick: Tick) -> bool:
        """Add the next tick; returns :attr:`ready`. A tick that breaks the stream resets it."""
        problem = self._problem(tick, self._ticks[-1][0] if self._ticks else None)
        if problem is not None:
            self._ticks.clear()
            if problem not in _RESTARTS:
                self.rejected[problem] += 1
                return False
            self.breaks[problem] += 1  # the tick itself is good: it starts the new history
        latent = None if self.vae is None else self.latent(tick.frame)
        self._ticks.append((tick, latent))
        return self.ready

    def latent(self, frame: np.ndarray) -> np.ndarray:
        """The VAE latent (float64) of a frame of the frame modality, each frame encoded once.

        Why: the live node (:mod:`hapticguide.serving.serve`) encodes a depth frame when
        it arrives, off the path from a tick's last sample to its prediction, and
        :meth:`push` finds the latent here. The encoder is the compiled one
        (:class:`~hapticguide.serving.depth_kernels.EncoderKernel`, equal to the VAE's to
        float32 rounding). Frames are told apart by identity: the cache
        holds each frame it keys, so its ``id`` cannot be reused, and keeps the last
        :data:`LATENT_CACHE` of them."""
        cached = self._latents.get(id(frame))
        if cached is not None and cached[0] is frame:
            return cached[1]
        z = self.encoder(frame).astype(np.float64)
        self._latents[id(frame)] = (frame, z)
        if len(self._latents) > LATENT_CACHE:
            self._latents.popitem(last=False)
        return z

    def _problem(self, tick: Tick, previous: Tick | None) -> str | None:
        values = [tick.robot, tick.human, tick.wheels]
        for m in self.vectors:
            v = tick.vectors.get(m.letter)
            if v is None:
                return f"missing {m.label}"
            values.append(v)
        if self.frames is not None and tick.frame is None:
            return f"missing {self.frames.label}"
        if not all(np.isfinite(v).all() for v in values):
            return "non-finite"
        if previous is not None:
            dt = tick.t_ns - previous.t_ns
            if dt <= 0:
                return "clock jump"
            if dt > GAP_PERIODS * self.tick_ns:
                return "gap"
        return None

    def predict(self, plan: RobotPlan) -> Prediction:
        """The next ``pred_steps`` poses of the person given the robot's ``plan``."""
        if not self.ready:
            raise RuntimeError(f"predictor has {len(self._ticks)} of the {self.obs + 1} "
                               "contiguous ticks it needs")
        robot_plan = np.asarray(plan.robot, dtype=np.float64)
        wheels_plan = np.asarray(plan.wheels, dtype=np.float64)
        if robot_plan.shape != (self.pred, 3) or wheels_plan.shape != (self.pred, 2):
            raise ValueError(f"robot plan must hold {self.pred} ticks: robot ({self.pred}, 3) "
                             f"and wheels ({self.pred}, 2); got {robot_plan.shape}, "
                             f"{wheels_plan.shape}")
        if not (np.isfinite(robot_plan).all() and np.isfinite(wheels_plan).all()):
            raise ValueError("robot plan holds NaN/inf values")
        ticks = [t for t, _ in self._ticks]
        robot_hist = np.stack([t.robot for t in ticks])
        robot = np.concatenate([robot_hist, robot_plan])
        wheels = np.concatenate([np.stack([t.wheels for t in ticks]), wheels_plan])
        r_norm, state, _ = self._inputs(robot, wheels, ticks, [z for _, z in self._ticks])
        out, spread = self.kernel.predict(r_norm, state, self.pred)
        rel = self.norm.inverse_transform(out[:, :3].astype(np.float64), registry.PERSON)
        t_last = ticks[-1].t_ns
        cov = yaw_sd = None
        if spread is not None:  # a non-finite spread is an error, never an output
            cov, yaw_sd = physical(spread, self.norm.scale(registry.PERSON))
            det = cov[:, 0, 0] * cov[:, 1, 1] - cov[:, 0, 1] ** 2
            if not (np.isfinite(cov).all() and np.isfinite(yaw_sd).all() and (det > 0).all()
                    and (yaw_sd > 0).all()):
                raise ValueError("the model's predicted covariances are not finite and "
                                 "positive definite (an overflowing or vanishing spread)")
            cov = rotate_covariance(cov, robot_plan[:, 2])
        return Prediction(t_last, t_last + self.tick_ns * np.arange(1, self.pred + 1),
                          rel, compose(robot_plan, rel), cov, yaw_sd)


    def _inputs(self, robot: np.ndarray, wheels: np.ndarray, ticks: Sequence[Tick],
                latents: Sequence[np.ndarray | None]
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Normalized model inputs of one window, the way training builds them.

        ``robot``/``wheels``: ``obs + pred + 1`` ticks (a history tick first, then the
        window); ``ticks``/``latents``: the first ``obs + 1`` of them as observed, or all
        when the person's future is recorded (adaptation). Returns R ``(obs + pred, 5)``,
        the observed state ``(obs, n_state)`` and the person's P on every tick of the
        window that ``ticks`` cover (unnormalized; the target when it is recorded).
        """
        r_feat = robot_features(robot, wheels)[1:]  # ticks 0 .. obs + pred - 1 of the window
        p_all = person_features(robot[1:len(ticks)], np.stack([t.human for t in ticks[1:]]))
        parts = {registry.PERSON: p_all[:self.obs]}
        for m in self.vectors:
            parts[m.letter] = np.stack([t.vectors[m.letter] for t in ticks[1:self.obs + 1]])
        if self.frames is not None:
            parts[self.frames.letter] = np.stack(latents[1:self.obs + 1])
        return (self.norm.transform(r_feat, registry.BASE),
                model_state(parts, self.groups, self.norm), p_all)

    def _runs(self, ticks: Iterable[Tick]) -> tuple[list[list[Tick]], Counter, Counter]:
        """``ticks`` cut into contiguous runs by the streaming rules (module docstring):
        a break starts a new run with its tick, a rejected tick ends the run."""
        runs: list[list[Tick]] = [[]]
        breaks, rejected = Counter(), Counter()
        for tick in ticks:
            problem = self._problem(tick, runs[-1][-1] if runs[-1] else None)
            if problem is None:
                runs[-1].append(tick)
            elif problem in _RESTARTS:
                breaks[problem] += 1
                runs.append([tick])
            else:
                rejected[problem] += 1
                runs.append([])
        return [r for r in runs if r], breaks, rejected

    def adapt(self, ticks: Iterable[Tick], *, layers: str = "head", max_steps: int = 40,
              eval_every: int = 5, lr: float = 1e-3, batch_size: int = 32,
              grad_clip: float = 5.0, val_fraction: float = 0.25,
              seed: int = 0) -> Adaptation:
        """Adapt the model to a new user from their first ticks on the robot.

        ``ticks``: a recording of the user walking with the robot (the person's recorded
        path is the target). Every window of ``obs + pred + 1`` contiguous ticks is a
        sample; gaps, clock jumps, NaN and missing modalities cut the stream as in
        :meth:`push`. The last ``val_fraction`` of the windows (in time) is held back; the
        weights :func:`hapticguide.models.adaptation.finetune` keeps are the best on it, the
        unadapted ones included, so the predictor never gets worse on those ticks. The
        normalizer is not refitted. Defaults: ``adapt`` section of ``params.yaml``, and its
        ``train.grad_clip``.
        """
        from hapticguide.models.adaptation import finetune, holdout_split

        start = time.perf_counter()
        samples, breaks, rejected = self.adaptation_windows(ticks)
        n = len(samples.target)
        if n < 2:
            raise ValueError(f"adaptation needs at least 2 windows of {self.obs + self.pred + 1}"
                             f" contiguous usable ticks; got {n} (breaks {dict(breaks)}, "
                             f"rejected {dict(rejected)})")
        train, val = holdout_split(samples.t_ns[:, 0], samples.t_ns[:, -1], val_fraction)
        if train.size == 0:
            raise ValueError(f"adaptation: {n} windows leave none to train on before the "
                             f"held-back {val.size} (record longer)")
        fit = finetune(self.net, samples.subset(train), samples.subset(val), layers=layers,
                       max_steps=max_steps, eval_every=eval_every, lr=lr,
                       batch_size=batch_size, grad_clip=grad_clip, seed=seed)
        before, after = fit.val_loss[0][1], min(v for _, v in fit.val_loss)
        adopted = fit.best_step > 0
        if adopted:
            self.net, self.kernel = fit.model, GRUKernel.from_model(fit.model)
        return Adaptation(adopted, int(train.size), int(val.size), before, after,
                          fit.best_step, time.perf_counter() - start, dict(breaks),
                          dict(rejected))

    def adaptation_windows(self, ticks: Iterable[Tick]
                           ) -> tuple[AdaptationWindows, Counter, Counter]:
        """Every window of ``obs + pred + 1`` contiguous usable ticks, as model inputs with
        the recorded path as target (normalized as in training), and the stream's breaks
        and rejected ticks."""
        runs, breaks, rejected = self._runs(ticks)
        n = self.obs + self.pred + 1
        robot_in, state_in, target, t_ns = [], [], [], []
        for run in runs:
            lat = (list(encode_frames(self.vae, np.stack([t.frame for t in run]))
                        .astype(np.float64)) if self.vae is not None else [None] * len(run))
            robot = np.stack([t.robot for t in run])
            wheels = np.stack([t.wheels for t in run])
            for i in range(len(run) - n + 1):
                r, s, p = self._inputs(robot[i:i + n], wheels[i:i + n], run[i:i + n],
                                       lat[i:i + n])
                robot_in.append(r)
                state_in.append(s)
                target.append(self.norm.transform(p[self.obs:], registry.PERSON))
                t_ns.append([t.t_ns for t in run[i + 1:i + n]])
        width = sum(len(self.norm.features[g]) for g in self.groups)
        return (AdaptationWindows(
            np.asarray(robot_in, np.float64).reshape(-1, n - 1, 5),
            np.asarray(state_in, np.float64).reshape(-1, self.obs, width),
            np.asarray(target, np.float64).reshape(-1, self.pred, 3),
            np.asarray(t_ns, np.int64).reshape(-1, n - 1)), breaks, rejected)


@dataclass
class AdaptationWindows(ModelData):
    """Model inputs of a stream's windows (:meth:`Predictor.adaptation_windows`)."""

    t_ns: np.ndarray  # (n, obs + pred) the ticks of each window

    def subset(self, idx: np.ndarray) -> AdaptationWindows:
        return AdaptationWindows(self.robot[idx], self.state[idx], self.target[idx],
                                 self.t_ns[idx])


@dataclass(frozen=True)
class Adaptation:
    """What :meth:`Predictor.adapt` did."""

    adopted: bool  # the adapted weights are in use (else they did not beat the old ones)
    train_windows: int
    val_windows: int  # held back: the last windows in time
    val_loss_before: float  # normalized MSE of P on the held-back windows, unadapted
    val_loss_after: float  # ... with the weights now in use (<= before)
    best_step: int
    seconds: float
    breaks: dict[str, int]
    rejected: dict[str, int]


def local_checkpoint(source: Path | str) -> Path:
    """A local checkpoint file for ``source``: a path, or an MLflow URI downloaded first.

    An MLflow model logged by the train stage (``runs:/<run_id>/model``, ``models:/...``)
    carries its checkpoint under ``artifacts/`` (:mod:`hapticguide.pipeline.gru_pyfunc`); an
    artifact URI of a ``.pt`` file works as well. It is read from MLflow's current tracking
    URI (``MLFLOW_TRACKING_URI``, or what the caller set: the CLI points it at the
    project's store).
    """
    text = str(source)
    if "://" in text or text.startswith(("runs:/", "models:/")):
        import mlflow.artifacts  # optional: only MLflow sources need it

        local = Path(mlflow.artifacts.download_artifacts(artifact_uri=text))
        if local.is_dir():
            found = sorted(local.glob("artifacts/*.pt"))
            if len(found) != 1:
                raise FileNotFoundError(f"MLflow model {text} holds no single hapticguide "
                                        f"checkpoint under artifacts/ (found {found})")
            local = found[0]
        return local
    path = Path(source)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    return path
