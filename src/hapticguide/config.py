"""Typed, validated view of ``params.yaml``.

Every section is a pydantic model that forbids unknown keys, so a typo in ``params.yaml``
fails at once with the dotted name of the offending key instead of being silently ignored.
Stages read only their own section; DVC tracks the same sections (see ``dvc.yaml``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import yaml
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from hapticguide import registry


class ParamsError(ValueError):
    """A parameter file that cannot be used; the message names the file and the key."""


def _ordered(r: tuple[float, float]) -> tuple[float, float]:
    if r[0] > r[1]:
        raise ValueError(f"range must be [low, high] with low <= high, got {list(r)}")
    return r


def _non_negative(r: tuple[float, float]) -> tuple[float, float]:
    if r[0] < 0:
        raise ValueError(f"range must not be negative, got {list(r)}")
    return r


def _positive(r: tuple[float, float]) -> tuple[float, float]:
    if r[0] <= 0:
        raise ValueError(f"range must be positive, got {list(r)}")
    return r


def _probabilities(r: tuple[float, float]) -> tuple[float, float]:
    if r[0] < 0 or r[1] > 1:
        raise ValueError(f"probabilities must lie in [0, 1], got {list(r)}")
    return r


Range = Annotated[tuple[float, float], AfterValidator(_ordered)]
NonNegRange = Annotated[Range, AfterValidator(_non_negative)]
PosRange = Annotated[Range, AfterValidator(_positive)]
Pos = Annotated[float, Field(gt=0)]
NonNeg = Annotated[float, Field(ge=0)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class RobotParams(_Strict):
    """Differential-drive guide and its path follower."""

    wheel_base_m: Pos
    speed_m_s: Range
    speed_change_m_s: NonNeg
    max_turn_rate_rad_s: Pos
    min_turn_radius_m: Pos
    max_accel_m_s2: Pos
    max_lateral_accel_m_s2: Pos
    stop_probability: Annotated[float, Field(ge=0, le=1)]
    stop_duration_s: Range
    wheel_lag_s: Pos
    wheel_noise: NonNeg
    lookahead_m: Pos
    waypoint_spacing_m: Range
    waypoint_turn_std_deg: NonNeg
    wall_margin_m: Pos
    device_offset_m: Pos
    footprint_radius_m: Pos
    wall_buffer_m: Pos

    def turn_radius(self, v: float) -> float:
        """The tightest turn at speed ``v``: the minimum radius, or wider where the
        turn-rate or the lateral-acceleration limit binds."""
        v = abs(v)
        return max(self.min_turn_radius_m, v / self.max_turn_rate_rad_s,
                   v * v / self.max_lateral_accel_m_s2)

    @model_validator(mode="after")
    def _footprint_fits(self) -> RobotParams:
        if self.footprint_radius_m < self.device_offset_m:
            raise ValueError(f"footprint_radius_m {self.footprint_radius_m} must cover the "
                             f"haptic device (device_offset_m {self.device_offset_m})")
        if self.wall_margin_m < self.footprint_radius_m:
            raise ValueError(f"wall_margin_m {self.wall_margin_m} must be at least "
                             f"footprint_radius_m {self.footprint_radius_m}: a waypoint "
                             "nearer the wall puts the robot's footprint in it")
        return self


class HapticParams(_Strict):
    """Planar haptic device: F = -k r - b dr/dt inside a circular workspace."""

    stiffness_n_m: Pos
    damping_ns_m: NonNeg
    workspace_radius_m: Pos


class PopulationParams(_Strict):
    """Ranges from which each participant's parameters are drawn (uniformly, seeded)."""

    reaction_delay_s: Range
    force_gain_m_s_per_n: Range
    pace_time_constant_s: Range
    pace_adaptation_s: Range
    heading_gain_per_s: Range
    anticipation_s: Range
    max_turn_rate_deg_s: Range
    max_speed_m_s: Range
    arm_reach_m: Range
    hand_lateral_m: Range
    step_width_m: NonNegRange
    yaw_osc_deg: Range
    cadence_scale: Range
    lean_m_per_n: Range
    body_scale: Range
    step_time_cv: NonNegRange
    step_width_sd_m: NonNegRange
    step_length_cv: NonNegRange
    pace_noise_m_s: NonNegRange
    pace_noise_tau_s: PosRange
    turn_noise_deg_s: NonNegRange
    turn_noise_tau_s: PosRange
    hesitation_probability: Annotated[Range, AfterValidator(_probabilities)]
    hesitation_s: NonNegRange
    turn_gain_sd: NonNegRange
    session_variation: Annotated[float, Field(ge=0, le=0.3)]


class SensorParams(_Strict):
    """Native sensor rates, noise, latency and dropouts of the recorder."""

    mocap_hz: Pos
    mocap_noise_m: NonNeg
    mocap_yaw_noise_deg: NonNeg
    mocap_latency_ms: Range
    occlusion_rate_hz: NonNeg
    occlusion_duration_s: Range
    haptic_hz: Pos
    haptic_noise_m: NonNeg
    haptic_latency_ms: Range
    cmd_hz: Pos
    cmd_latency_ms: Range
    depth_hz: Pos
    depth_camera: Literal["triggered", "free"]
    depth_exposure_ms: NonNeg
    depth_jitter_ms: NonNeg
    depth_latency_ms: Range
    depth_drop_probability: Annotated[float, Field(ge=0, le=1)]
    stamp_jitter_ms: NonNeg


class SimParams(_Strict):
    """The ``sim`` section: what ``simulate`` generates."""

    seed: int
    out_dir: str
    participants: Annotated[list[str], Field(min_length=1)]
    sessions_per_participant: Annotated[int, Field(ge=1)]
    duration_s: Range
    physics_hz: Annotated[float, Field(ge=100)]
    workers: Annotated[int, Field(ge=1)]
    room_m: Pos
    start_time_ns: Annotated[int, Field(ge=0)]
    robot: RobotParams
    haptic: HapticParams
    population: PopulationParams
    sensors: SensorParams

    @model_validator(mode="after")
    def _room_fits_the_robot(self) -> SimParams:
        # the start region (wall_margin_m + 0.5 from the walls) must exist, and the robot
        # must be able to circle at its widest turn inside the room (sim.room.WallGuard)
        rp = self.robot
        need = 2 * max(rp.wall_margin_m + 0.5, rp.turn_radius(rp.speed_m_s[1])
                       + rp.footprint_radius_m + rp.wall_buffer_m)
        if self.room_m <= need:
            raise ValueError(f"room_m {self.room_m} is too small for the robot: it needs more "
                             f"than {need:.2f} m (its margins and turning circle)")
        return self

    @field_validator("participants")
    @classmethod
    def _unique_ids(cls, v: list[str]) -> list[str]:
        if len(set(v)) != len(v):
            raise ValueError(f"participant ids must be unique, got {v}")
        bad = [p for p in v if not p or "/" in p or p.startswith(".")]
        if bad:
            raise ValueError(f"participant ids must be plain folder names, got {bad}")
        return v


class TopicMap(_Strict):
    """Which topic carries each logical stream: the three required ones, and one key per
    declared modality (:mod:`hapticguide.registry`), ``null`` where the robot lacks it."""

    model_config = ConfigDict(extra="allow", frozen=True)

    robot_pose: str
    human_pose: str
    robot_cmd: str

    @model_validator(mode="after")
    def _modality_keys(self) -> TopicMap:
        given = dict(self.__pydantic_extra__ or {})
        declared = [m.key for m in registry.modalities()]
        unknown = sorted(set(given) - set(declared))
        if unknown:
            raise ValueError(f"unknown streams {unknown}; streams: robot_pose, human_pose, "
                             f"robot_cmd and the declared modalities {declared}")
        missing = [k for k in declared if k not in given]
        if missing:
            raise ValueError(f"no entry for the declared modalities {missing} (a topic, or "
                             "null where the robot does not record it)")
        bad = {k: v for k, v in given.items() if v is not None and not isinstance(v, str)}
        if bad:
            raise ValueError(f"topics must be strings or null, got {bad}")
        return self


class IngestParams(_Strict):
    """The ``ingest`` section (sync stage)."""

    raw_dir: str
    out_dir: str
    report: str
    tick_hz: Pos
    time_source: Literal["header", "log"]
    topics: TopicMap
    wheel_base_m: Pos
    max_gap_s: Pos
    depth_tolerance_s: Pos
    depth_size: tuple[Annotated[int, Field(ge=8)], Annotated[int, Field(ge=8)]]
    min_ticks: Annotated[int, Field(ge=1)]
    on_error: Literal["fail", "skip"]
    workers: Annotated[int, Field(ge=1)]


class WindowParams(_Strict):
    """The ``windows`` section: the paper's 8 observed + 12 predicted ticks."""

    obs_steps: Annotated[int, Field(ge=1)]
    pred_steps: Annotated[int, Field(ge=1)]
    robot_history_steps: Annotated[int, Field(ge=1)]
    synced_dir: str
    out_dir: str
    max_rows_per_shard: Annotated[int, Field(ge=100)]


class FoldParams(_Strict):
    """The ``folds`` section: cross-validation protocols and normalizers."""

    seed: int
    seen_folds: Annotated[int, Field(ge=2)]
    val_fraction: Annotated[float, Field(gt=0, lt=1)]
    out: str
    norm_dir: str


class VaeParams(_Strict):
    """The ``vae`` section: the depth VAE trained per fold on training-session frames."""

    epochs: Annotated[int, Field(ge=1)]
    batch_size: Annotated[int, Field(ge=1)]
    lr: Pos
    latent_dim: Annotated[int, Field(ge=1)]
    beta: NonNeg
    max_depth_mm: Pos
    seed: int
    threads: Annotated[int, Field(ge=1)]
    models_dir: str
    latents_dir: str


def _variant(name: str) -> str:
    registry.variant(name)  # raises with the valid names
    return name


#: a variant name: ``R`` plus modality letters (:func:`hapticguide.registry.variants`)
VariantName = Annotated[str, AfterValidator(_variant)]


Probability = Annotated[float, Field(ge=0, lt=1)]


def _per_group(values: dict[str, float]) -> dict[str, float]:
    want = registry.groups()
    if set(values) != set(want):
        raise ValueError(f"give one value per state group {list(want)}, got {sorted(values)}")
    return {g: values[g] for g in want}


#: a value per state group of the observed inputs (``P`` and each modality's letter)
GroupProbabilities = Annotated[dict[str, Probability], AfterValidator(_per_group)]
GroupScales = Annotated[dict[str, NonNeg], AfterValidator(_per_group)]  # normalized units


class TrainParams(_Strict):
    """The ``train`` section: the paper's residual GRU, one model per fold and seed."""

    modalities: Annotated[list[VariantName], Field(min_length=1)]
    max_epochs: Annotated[int, Field(ge=1)]
    patience: Annotated[int, Field(ge=1)]
    batch_size: Annotated[int, Field(ge=1)]
    lr: Pos
    lr_factor: Annotated[float, Field(gt=0, le=1)]
    lr_patience: Annotated[int, Field(ge=0)]
    hidden: Annotated[int, Field(ge=1)]
    grad_clip: Pos
    weight_decay: NonNeg  # decoupled (AdamW)
    dropout: Probability  # between the two GRU cells
    input_dropout: GroupProbabilities
    input_noise: GroupScales
    seeds: Annotated[int, Field(ge=1)] | Annotated[
        list[Annotated[int, Field(ge=0)]], Field(min_length=1)]
    device: Literal["auto", "cpu", "cuda"]
    #: how the Gaussian-head models are made: ``joint`` trains each end to end by NLL (a
    #: second stack), ``frozen`` fits the spread layer alone on the trained point model
    #: (hapticguide.models.frozen_head)
    gaussian_head: Literal["joint", "frozen"]
    threads: Annotated[int, Field(ge=1)]
    models_dir: str
    predictions_dir: str
    report_dir: str

    @model_validator(mode="after")
    def _check(self) -> TrainParams:
        if self.patience > self.max_epochs:
            raise ValueError(f"train.patience ({self.patience}) must not exceed "
                             f"train.max_epochs ({self.max_epochs})")
        if isinstance(self.seeds, list) and len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"train.seeds lists a seed twice: {self.seeds}")
        return self

    @property
    def seed_list(self) -> list[int]:
        """The seeds trained: ``seeds`` itself, or ``1 .. seeds`` when it is a count."""
        return list(range(1, self.seeds + 1)) if isinstance(self.seeds, int) else self.seeds


class BaselineParams(_Strict):
    """The ``baselines`` section: non-learned predictors evaluated on the same windows."""

    methods: Annotated[list[Literal["delayed_robot", "const_velocity", "const_relative"]],
                       Field(min_length=1)]
    max_delay_steps: Annotated[int, Field(ge=0)]


class RidgeParams(_Strict):
    """The ``ridge`` section: the closed-form linear reference on each variant's inputs."""

    penalties: Annotated[list[Pos], Field(min_length=1)]


class ReptileParams(_Strict):
    """Meta-learned initialisation for adaptation (Reptile), on training participants."""

    iterations: Annotated[int, Field(ge=1)]  # meta updates
    inner_steps: Annotated[int, Field(ge=1)]  # adaptation steps per task (one participant)
    task_sessions: Annotated[int, Field(ge=1)]  # sessions a task adapts on
    meta_lr: Annotated[float, Field(gt=0, le=1)]  # step towards the adapted weights


class AdaptParams(_Strict):
    """The ``adapt`` section: few-shot adaptation to a held-out participant (``unseen``)."""

    modalities: Annotated[list[VariantName], Field(min_length=1)]
    shots: Annotated[list[Annotated[int, Field(ge=1)]], Field(min_length=1)]
    methods: Annotated[list[Literal["finetune_head", "finetune_last", "finetune_all",
                                    "reptile"]], Field(min_length=1)]
    max_steps: Annotated[int, Field(ge=1)]  # gradient steps at most, best validation kept
    eval_every: Annotated[int, Field(ge=1)]  # steps between validation losses
    lr: Pos
    batch_size: Annotated[int, Field(ge=1)]
    val_fraction: Annotated[float, Field(gt=0, lt=1)]  # held back per adaptation session
    reptile: ReptileParams
    out_dir: str
    report_dir: str

    @model_validator(mode="after")
    def _check(self) -> AdaptParams:
        if len(set(self.shots)) != len(self.shots):
            raise ValueError(f"adapt.shots lists a count twice: {self.shots}")
        return self


class TrackingParams(_Strict):
    """The ``tracking`` section: where the stages keep what they log to MLflow."""

    journal_dir: str  # one run journal per stage (hapticguide.pipeline.run_journal)


class CalibrationParams(_Strict):
    """Settings of the simulator calibration report (delayed-robot baseline, spread)."""

    max_delay_steps: Annotated[int, Field(ge=1)]
    spread_points: Annotated[int, Field(ge=1)]  # branch instants per session
    spread_replicas: Annotated[int, Field(ge=2)]  # futures per instant, recorded included
    spread_horizon_s: Pos
    truth_file: str  # the simulator's truth (simulate writes it, calibrate reads it)
    report_json: str


class Params(_Strict):
    """The whole ``params.yaml``."""

    sim: SimParams
    ingest: IngestParams
    windows: WindowParams
    folds: FoldParams
    vae: VaeParams
    train: TrainParams
    baselines: BaselineParams
    ridge: RidgeParams
    adapt: AdaptParams
    calibration: CalibrationParams
    tracking: TrackingParams

    @model_validator(mode="after")
    def _check(self) -> Params:
        sensors = self.sim.sensors
        if (self.ingest.raw_dir == self.sim.out_dir and sensors.depth_camera == "triggered"
                and self.ingest.depth_tolerance_s * 1000 < sensors.depth_exposure_ms / 2):
            raise ValueError(
                f"ingest.depth_tolerance_s ({self.ingest.depth_tolerance_s} s) is shorter than "
                f"half of sim.sensors.depth_exposure_ms ({sensors.depth_exposure_ms} ms): the "
                "triggered camera's frames are stamped mid-exposure, before the tick, so no "
                "tick would get depth")
        missing = [m for m in self.adapt.modalities if m not in self.train.modalities]
        if missing:
            raise ValueError(f"adapt.modalities {missing} are not trained (train.modalities "
                             f"{self.train.modalities})")
        return self


def _format_error(path: Path, err: ValidationError) -> str:
    lines = [f"{path}: invalid parameters"]
    for e in err.errors():
        key = ".".join(str(p) for p in e["loc"])
        msg = "unknown key" if e["type"] == "extra_forbidden" else e["msg"]
        lines.append(f"  {key}: {msg}")
    return "\n".join(lines)


def parse_params(data: dict, source: Path | str = "params.yaml") -> Params:
    """Validate a parsed params mapping; errors name ``source`` and every bad key."""
    try:
        return Params.model_validate(data)
    except ValidationError as err:
        raise ParamsError(_format_error(Path(source), err)) from None


def load_params(path: Path | str = "params.yaml") -> Params:
    """Read and validate ``params.yaml``."""
    path = Path(path)
    if not path.is_file():
        raise ParamsError(f"{path}: parameter file not found")
    with path.open() as fh:
        data = yaml.safe_load(fh) or {}
    if not isinstance(data, dict):
        raise ParamsError(f"{path}: top level must be a mapping of sections")
    return parse_params(data, path)
