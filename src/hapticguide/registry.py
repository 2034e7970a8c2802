"""The modality registry: the input streams and the variants made of them, declared once.

Every model reads the robot (``R``: wheel speeds and its pose change, on every tick) and
the person's past poses (``P``, on the observed ticks). A *modality* is a further input
stream a robot may or may not record; a *variant* is ``R`` plus a set of modalities, named
by their letters in declaration order (``R``, ``RH``, ``RD``, ``RHD``): that name is the one
spelling in ``params.yaml``, paths and MLflow tags, and tables print its :attr:`Variant.label`
(``R+H``), the paper's notation, derived from the name.

A :class:`Modality` says everything the layers need of its stream:

- ingest (:mod:`hapticguide.data.ingest.streams`): its topic-map key (``ingest.topics``) and
  the ROS 2 message types it accepts, with the decoded columns it keeps
  (:mod:`hapticguide.data.ingest.cdr` decodes fixed-layout types);
- sync (:mod:`hapticguide.data.ingest.sync`) and live sync: a vector stream is interpolated
  linearly onto the ticks (no interpolation across ``ingest.max_gap_s``) and stored as its
  :attr:`Modality.features` (nullable float64 columns of the synced table); a frame stream
  (depth) keeps the newest frame at or before each tick;
- windows (:mod:`hapticguide.data.windows`): a vector stream's window column is its letter
  (``steps x features``, null when an observed tick lacks it); a frame stream stores each
  tick's frame stamp, and the fold's VAE turns frames into latents;
- normalization and the model: its letter names its normalizer group, and a variant's state
  input is ``P`` then its modalities' groups in declaration order.

Adding a vector stream (an IMU, a force sensor) is one entry in :data:`MODALITIES` (or a
:func:`registered` block), a ``null`` or a topic for its key under ``ingest.topics``, its
groups under ``train.input_dropout`` / ``train.input_noise``, and a decoder layout if its
message type is new. ``tests/test_toy_modality.py`` does exactly that, end to end.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass

BASE = "R"  #: the letter every variant starts with: the robot, read on every tick
PERSON = "P"  #: the person's past poses: the first state group of every variant


@dataclass(frozen=True)
class Modality:
    """One optional input stream (module docstring)."""

    letter: str  #: variant letter, window column (vector kind) and normalizer group
    key: str  #: ``ingest.topics`` key, and the stream's name in reports and live sync
    label: str  #: what messages and tables call it
    #: accepted ROS 2 message type -> the columns of its decoded fields that are kept
    message_types: Mapping[str, tuple[int, ...]]
    #: vector kind: the synced columns and window features, SI units; frames: ``()``
    features: tuple[str, ...] = ()
    frames: bool = False  #: images turned into latents by the fold's VAE (depth)

    @property
    def window_column(self) -> str:
        """The window shards' column: the features (vector) or each tick's frame stamp."""
        return f"{self.key}_t_ns" if self.frames else self.letter


HAPTIC = Modality(
    letter="H", key="haptic", label="haptic",
    message_types={"geometry_msgs/msg/PointStamped": (0, 1),
                   "geometry_msgs/msg/PoseStamped": (0, 1),
                   "geometry_msgs/msg/Vector3Stamped": (0, 1)},
    features=("r_x", "r_y"))  # end effector in the device frame, m
DEPTH = Modality(
    letter="D", key="depth", label="depth",
    message_types={"sensor_msgs/msg/Image": (), "sensor_msgs/msg/CompressedImage": ()},
    frames=True)

#: the declared modalities, in variant-letter order
MODALITIES: list[Modality] = [HAPTIC, DEPTH]


def modalities() -> tuple[Modality, ...]:
    return tuple(MODALITIES)


def vector_modalities() -> tuple[Modality, ...]:
    return tuple(m for m in MODALITIES if not m.frames)


def frame_modality() -> Modality | None:
    """The one frame stream (depth), if declared: the VAE path handles one."""
    return next((m for m in MODALITIES if m.frames), None)


def by_key(key: str) -> Modality:
    for m in MODALITIES:
        if m.key == key:
            return m
    raise KeyError(f"no modality with topic-map key {key!r}; declared: "
                   f"{[m.key for m in MODALITIES]}")


def groups() -> tuple[str, ...]:
    """Every state group, in input order: ``P``, then each modality's letter."""
    return (PERSON, *(m.letter for m in MODALITIES))


@dataclass(frozen=True)
class Variant:
    """``R`` plus ``modalities`` (module docstring)."""

    modalities: tuple[Modality, ...]

    @property
    def name(self) -> str:
        return BASE + "".join(m.letter for m in self.modalities)

    @property
    def label(self) -> str:
        """The paper's notation: ``R+H+D``."""
        return "+".join([BASE, *(m.letter for m in self.modalities)])

    @property
    def groups(self) -> tuple[str, ...]:
        """The state groups the variant reads on the observed ticks, in input order."""
        return (PERSON, *(m.letter for m in self.modalities))

    @property
    def frames(self) -> Modality | None:
        """The frame stream it reads (depth), if any."""
        return next((m for m in self.modalities if m.frames), None)


def variants() -> tuple[Variant, ...]:
    """Every variant of the declared modalities: ``R``, ``RH``, ``RD``, ``RHD``, ... (bit
    ``i`` of the position is the ``i``-th declared modality)."""
    return tuple(Variant(tuple(m for i, m in enumerate(MODALITIES) if mask >> i & 1))
                 for mask in range(2 ** len(MODALITIES)))


def variant(name: str) -> Variant:
    """The variant named ``name``; a clear error lists the valid names."""
    for v in variants():
        if v.name == name:
            return v
    raise ValueError(f"unknown variant {name!r}; variants of the declared modalities: "
                     f"{[v.name for v in variants()]}")


def label(name: str) -> str:
    """The table label of a variant name; other method names (baselines) unchanged."""
    try:
        return variant(name).label
    except ValueError:
        return name


@contextmanager
def registered(m: Modality) -> Iterator[Modality]:
    """``m`` declared for the duration of the block (a test's or a plug-in's stream)."""
    if any(x.letter == m.letter or x.key == m.key for x in MODALITIES) or m.letter in (
            BASE, PERSON):
        raise ValueError(f"modality {m.letter}/{m.key} clashes with a declared one")
    MODALITIES.append(m)
    try:
        yield m
    finally:
        MODALITIES.remove(m)
