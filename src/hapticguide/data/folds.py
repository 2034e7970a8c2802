"""Cross-validation folds of the two protocols, written to ``folds.out``.

- ``seen`` (Table I analogue): ``folds.seen_folds`` folds split by *session*, stratified by
  participant. Each participant's sessions are shuffled with a generator seeded by
  ``(folds.seed, participant)`` and dealt round-robin over the folds; the deal continues
  where the previous participant's ended, so fold sizes stay balanced when counts are not
  multiples of the fold count. Every participant is in every fold's test set (hence the
  requirement of at least ``seen_folds`` sessions each) and every session is test exactly once.
- ``unseen`` (Table II analogue): leave one participant out. Fold ``k`` tests all sessions
  of the ``k``-th participant (sorted ids) and trains on the others.

In every fold a share ``folds.val_fraction`` of the training sessions (at least one) is held
out as ``val`` for model selection (checkpoint choice, early stopping); normalizers and the
baseline's ``n`` are fitted on ``train`` only. The share is allocated to participants in
proportion to their training sessions (largest remainder, ties broken by the seeded
generator) and never takes a participant's last training session unless nothing else is left.

Only sessions with at least one window take part; the others are listed under ``excluded``
with the reason. Sessions are ids ``"participant/session"``, the same ids as the window
shards. File format (JSON)::

    {"format_version": 1, "seed": 7, "seen_folds": 5, "val_fraction": 0.15,
     "participants": ["p01", ...], "sessions": ["p01/s000", ...],
     "excluded": {"p03/s007": "no run of 24 consecutive ticks ..."},
     "protocols": {
       "seen":   [{"protocol": "seen", "fold": 0, "name": "seen-0", "participant": null,
                   "train": [...], "val": [...], "test": [...],
                   "windows": {"train": 812, "val": 140, "test": 230}}, ...],
       "unseen": [{"protocol": "unseen", "fold": 0, "name": "unseen-0",
                   "participant": "p01", ...}, ...]}}

``windows`` is present when :func:`make_folds` was given per-session window counts. In
code a fold is a :class:`Fold` (:func:`iter_folds`, :func:`get_fold`); the file holds its
:meth:`Fold.to_dict`.
"""

from __future__ import annotations

import json
import math
import zlib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hapticguide.config import FoldParams, Params
from hapticguide.io import atomic_write_json

FORMAT_VERSION = 1
PROTOCOLS = ("seen", "unseen")
ROLES = ("train", "val", "test")


@dataclass(frozen=True)
class Fold:
    """One fold of a protocol: the session ids (``participant/session``) of each role."""

    protocol: str
    fold: int
    name: str  #: ``<protocol>-<fold>``
    participant: str | None  #: ``unseen``: the held-out participant; ``seen``: None
    train: tuple[str, ...]
    val: tuple[str, ...]  #: model selection (early stopping, checkpoints, penalties)
    test: tuple[str, ...]
    windows: Mapping[str, int] | None = None  #: windows per role, when counted

    def sessions(self, role: str) -> tuple[str, ...]:
        """The sessions of ``role`` (one of :data:`ROLES`)."""
        if role not in ROLES:
            raise ValueError(f"unknown role {role!r}; roles: {ROLES}")
        return getattr(self, role)

    def to_dict(self) -> dict[str, Any]:
        """The fold's entry in ``folds.json``."""
        out: dict[str, Any] = {"protocol": self.protocol, "fold": self.fold, "name": self.name,
                               "participant": self.participant, "train": list(self.train),
                               "val": list(self.val), "test": list(self.test)}
        if self.windows is not None:
            out["windows"] = dict(self.windows)
        return out

    @classmethod
    def from_dict(cls, entry: Mapping[str, Any]) -> Fold:
        return cls(entry["protocol"], int(entry["fold"]), entry["name"], entry["participant"],
                   tuple(entry["train"]), tuple(entry["val"]), tuple(entry["test"]),
                   entry.get("windows"))


def _rng(*key: int | str) -> np.random.Generator:
    """Generator seeded by a tuple; strings via CRC32, stable across runs and platforms."""
    ints = [k if isinstance(k, int) else zlib.crc32(k.encode()) for k in key]
    return np.random.default_rng([abs(i) for i in ints])


def _ids(participant: str, sessions: Sequence[str]) -> list[str]:
    return [f"{participant}/{s}" for s in sorted(sessions)]


def _split_val(train: Mapping[str, list[str]], fraction: float, rng: np.random.Generator,
               where: str) -> tuple[list[str], list[str]]:
    """Hold out ``fraction`` of the training sessions, stratified by participant."""
    sizes = {p: len(s) for p, s in train.items() if s}
    total = sum(sizes.values())
    if total < 2:
        raise ValueError(f"{where}: only {total} training session(s); at least 2 are needed "
                         "to hold out a validation session")
    n_val = min(max(1, math.floor(fraction * total + 0.5)), total - 1)
    parts = sorted(sizes)
    quota = {p: n_val * sizes[p] / total for p in parts}
    take = {p: min(math.floor(quota[p]), sizes[p] - 1) for p in parts}
    tiebreak = dict(zip(parts, rng.permutation(len(parts)), strict=True))
    by_remainder = sorted(parts, key=lambda p: (-(quota[p] - math.floor(quota[p])),
                                                tiebreak[p]))
    # largest remainder first, keeping >= 1 training session per participant ...
    while sum(take.values()) < n_val:
        room = [p for p in by_remainder if take[p] < sizes[p] - 1]
        if not room:
            break
        take[room[0]] += 1
        by_remainder.remove(room[0])
        by_remainder.append(room[0])
    # ... unless every participant is down to one: then the largest gives its last one
    while sum(take.values()) < n_val:
        p = max(parts, key=lambda q: (sizes[q] - take[q], -tiebreak[q]))
        take[p] += 1
    train_out: list[str] = []
    val: list[str] = []
    for p in parts:
        shuffled = [train[p][i] for i in rng.permutation(sizes[p])]
        val += shuffled[: take[p]]
        train_out += shuffled[take[p]:]
    return sorted(train_out), sorted(val)


def _fold(protocol: str, k: int, participant: str | None, train: Mapping[str, list[str]],
          test: list[str], params: FoldParams,
          windows: Mapping[str, int] | None) -> Fold:
    rng = _rng(params.seed, "val", protocol, k)
    tr, val = _split_val(train, params.val_fraction, rng, f"{protocol} fold {k}")
    roles = {"train": tuple(tr), "val": tuple(val), "test": tuple(sorted(test))}
    counts = None if windows is None else {
        r: int(sum(windows.get(s, 0) for s in roles[r])) for r in ROLES}
    return Fold(protocol, k, f"{protocol}-{k}", participant, **roles, windows=counts)


def seen_folds(sessions: Mapping[str, Sequence[str]], params: FoldParams,
               windows: Mapping[str, int] | None = None) -> list[Fold]:
    """``seen`` protocol: session-level folds, every participant in every test set."""
    k = params.seen_folds
    short = {p: len(s) for p, s in sorted(sessions.items()) if len(s) < k}
    if short:
        raise ValueError(
            f"seen protocol: folds.seen_folds = {k} needs at least {k} sessions with windows "
            f"per participant (each participant is tested in every fold); too few: "
            + ", ".join(f"{p} has {n}" for p, n in short.items())
            + ". Lower folds.seen_folds or record more sessions.")
    share: dict[int, dict[str, list[str]]] = {f: {} for f in range(k)}
    offset = 0
    for p in sorted(sessions):
        ids = _ids(p, sessions[p])
        order = _rng(params.seed, "seen", p).permutation(len(ids))
        for i, j in enumerate(order):
            share[(offset + i) % k].setdefault(p, []).append(ids[j])
        offset = (offset + len(ids)) % k
    folds = []
    for f in range(k):
        test = [s for p in sorted(share[f]) for s in share[f][p]]
        train = {p: [s for g in range(k) if g != f for s in share[g].get(p, [])]
                 for p in sorted(sessions)}
        folds.append(_fold("seen", f, None, train, test, params, windows))
    return folds


def unseen_folds(sessions: Mapping[str, Sequence[str]], params: FoldParams,
                 windows: Mapping[str, int] | None = None) -> list[Fold]:
    """``unseen`` protocol: leave one participant out; fold id = the participant's index."""
    parts = sorted(sessions)
    if len(parts) < 2:
        raise ValueError(f"unseen protocol (leave one participant out) needs at least 2 "
                         f"participants with windows, got {len(parts)}: {parts}")
    folds = []
    for k, held in enumerate(parts):
        train = {p: _ids(p, sessions[p]) for p in parts if p != held}
        folds.append(_fold("unseen", k, held, train, _ids(held, sessions[held]), params,
                           windows))
    return folds


def make_folds(sessions: Mapping[str, Sequence[str]], params: FoldParams | Params, *,
               excluded: Mapping[str, str] | None = None,
               windows: Mapping[str, int] | None = None) -> dict[str, Any]:
    """Both protocols' folds for ``{participant: [session, ...]}`` (sessions with windows).

    ``excluded`` (``{"p/s": reason}``) is recorded as is; ``windows`` (``{"p/s": count}``)
    adds per-role window counts to each fold. Raises ``ValueError`` naming the problem when a
    protocol is impossible (a participant with fewer sessions than ``seen_folds``, fewer
    than two participants, a fold with fewer than two training sessions).
    """
    fp = params.folds if isinstance(params, Params) else params
    clean: dict[str, list[str]] = {}
    for p, ss in sessions.items():
        if not ss:
            continue  # a participant without windowed sessions simply takes no part
        if len(set(ss)) != len(ss):
            raise ValueError(f"participant {p}: duplicate session ids {sorted(ss)}")
        clean[p] = sorted(ss)
    if not clean:
        raise ValueError("no session has windows: nothing to split into folds")
    both = sorted(set(excluded or {}) & {s for p in clean for s in _ids(p, clean[p])})
    if both:
        raise ValueError(f"sessions both taking part and excluded: {both[:5]}")
    folds = {
        "format_version": FORMAT_VERSION,
        "seed": fp.seed, "seen_folds": fp.seen_folds, "val_fraction": fp.val_fraction,
        "participants": sorted(clean),
        "sessions": [s for p in sorted(clean) for s in _ids(p, clean[p])],
        "excluded": dict(sorted((excluded or {}).items())),
        "protocols": {"seen": [f.to_dict() for f in seen_folds(clean, fp, windows)],
                      "unseen": [f.to_dict() for f in unseen_folds(clean, fp, windows)]},
    }
    validate_folds(folds)
    return folds


def validate_folds(folds: Mapping[str, Any]) -> None:
    """Check the invariants every consumer relies on; ``ValueError`` names the broken one."""
    everyone = set(folds["sessions"])
    for protocol in PROTOCOLS:
        tested: dict[str, int] = {}
        for f in iter_folds(folds, protocol):
            roles = {r: set(f.sessions(r)) for r in ROLES}
            for a, b in (("train", "val"), ("train", "test"), ("val", "test")):
                both = roles[a] & roles[b]
                if both:
                    raise ValueError(f"{f.name}: sessions in both {a} and {b}: "
                                     f"{sorted(both)[:5]}")
            union = roles["train"] | roles["val"] | roles["test"]
            if union != everyone:
                raise ValueError(f"{f.name}: roles do not cover the sessions exactly "
                                 f"(missing {sorted(everyone - union)[:5]}, unknown "
                                 f"{sorted(union - everyone)[:5]})")
            if not roles["train"] or not roles["val"] or not roles["test"]:
                raise ValueError(f"{f.name}: empty role")
            for s in roles["test"]:
                tested[s] = tested.get(s, 0) + 1
            if protocol == "unseen":
                held = f.participant
                if {s.split("/", 1)[0] for s in roles["test"]} != {held}:
                    raise ValueError(f"{f.name}: test is not exactly participant {held}")
                if any(s.split("/", 1)[0] == held for s in roles["train"] | roles["val"]):
                    raise ValueError(f"{f.name}: held-out participant {held} in train/val")
        if protocol == "seen" and (set(tested) != everyone or set(tested.values()) != {1}):
            raise ValueError("seen: not every session is test in exactly one fold")


def write_folds(folds: Mapping[str, Any], path: Path | str) -> Path:
    """Validate and write ``folds.json`` atomically."""
    validate_folds(folds)
    path = Path(path)
    atomic_write_json(folds, path)
    return path


def load_folds(path: Path | str) -> dict[str, Any]:
    """Read and validate ``folds.json``."""
    folds = json.loads(Path(path).read_text())
    validate_folds(folds)
    return folds


def iter_folds(folds: Mapping[str, Any],
               protocol: str | None = None) -> Iterator[Fold]:
    """Every fold (of one protocol, or of both in ``PROTOCOLS`` order) of a ``folds.json``
    document (:func:`load_folds`)."""
    for p in (protocol,) if protocol else PROTOCOLS:
        for entry in folds["protocols"][p]:
            yield Fold.from_dict(entry)


def get_fold(folds: Mapping[str, Any], protocol: str, fold: int) -> Fold:
    """One fold; ``KeyError`` naming what exists when it does not."""
    if protocol not in folds["protocols"]:
        raise KeyError(f"unknown protocol {protocol!r}; have {list(folds['protocols'])}")
    found = list(iter_folds(folds, protocol))
    for f in found:
        if f.fold == fold:
            return f
    raise KeyError(f"{protocol} has no fold {fold}; have {[f.fold for f in found]}")
