"""``hapticguide serve``: the predictor as a ROS 2 node over DDS.

It subscribes to the topics of the topic map (``params.yaml: ingest.topics``), decodes each
sample with the ingest's code (:mod:`hapticguide.serving.live_decode`), turns samples into
ticks with :class:`~hapticguide.serving.live_sync.LiveSync`, and handles every tick as
``hapticguide predict`` does (:func:`hapticguide.serving.replay.replay_tick`): the same
``nav_msgs/Path`` and ``tf2_msgs/TFMessage`` messages, built by the same code
(:func:`~hapticguide.serving.replay.replay_messages`), are published on the same topics
(:func:`hapticguide.serving.replay.output_topics`). A recording played into it
(``hapticguide play``) therefore gets the answer ``predict`` gives offline.

Only the optional streams the model reads are subscribed (:func:`model_ingest`).

The robot's plan: the model decodes with the robot's motion over the next 3 s. No planner
topic is read yet. With ``plan="recorded"`` (the default), as in ``predict``, the robot's
actual motion stands in for it: a tick is predicted once the ``pred_steps`` ticks after it
have arrived, 3 s late, and ``/hapticguide/actual`` carries the recorded future. With
``plan="hold"`` the robot is assumed to keep its current wheel speeds
(:func:`hapticguide.serving.robot_plan.hold_plan`): the prediction comes at the tick itself,
and there is no ``actual`` path to publish.

A reader is created for a mapped topic once a writer on it is discovered, with the type
that writer announces. A writer of a type the ingest cannot read for that stream, or of a
second type on a topic already read, gets no reader: it is counted per topic and type and
named in a warning, and the node keeps serving the other topics. Samples are handled in
the order they were published (their source timestamps), batch by batch; malformed ones
are counted per topic, not fatal. Every ``status_every_s`` the node prints one status
line (:meth:`LiveServer.status`).
Stamps are the header stamps, as in the sync stage; unstamped types (``Twist``) and
``time_source: log`` use the DDS source timestamp, the writer's clock (``hapticguide play``
sets it to the recording's log time).

Latency: a depth image is downsampled as it arrives and encoded by the VAE once the batch
it came in is handled (:meth:`LiveServer._encode_arrived`), both by compiled kernels
(:mod:`hapticguide.serving.depth_kernels`), so a prediction seldom waits for the VAE.
:class:`StageClock` times each stage of the node's work (``bench/bench_serve.py``).
"""

from __future__ import annotations

import gc
import json
import signal
import sys
import threading
import time
from collections import Counter, deque
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hapticguide import registry
from hapticguide.config import IngestParams
from hapticguide.data.ros2msgs import schema_text
from hapticguide.serving.dds import Bus, Publication, RawReader, RawWriter
from hapticguide.serving.depth_kernels import downsample_frame
from hapticguide.serving.live_decode import (
    SampleError,
    WireTypeError,
    check_type,
    decode_frame,
    decode_value,
    frame_types,
)
from hapticguide.serving.live_sinks import FoxgloveView, McapRecorder
from hapticguide.serving.live_sync import LiveSync
from hapticguide.serving.predictor import Predictor
from hapticguide.serving.replay import (
    accounting,
    load_predictor,
    output_topics,
    push,
    replay_messages,
    replay_tick,
)
from hapticguide.serving.robot_plan import hold_plan
from hapticguide.serving.ticks import Tick

#: where the robot's motion over the predicted ticks comes from (module docstring)
PLANS = ("recorded", "hold")
#: the node's work on a batch of samples, in the order a sample goes through it
#: (:class:`StageClock`): DDS take, CDR decoding of poses, command and vectors, depth
#: decoding (CDR and pixels at the camera's size), depth downsampling, live sync, VAE
#: encoding, the predictor (history, features, normalization, network, world transform),
#: building, encoding and writing the messages
STAGES = ("take", "decode", "depth_decode", "downsample", "sync", "vae", "network",
          "publish")
ANSWERS_KEPT = 10_000  # timed predictions a node keeps (40 min at 4 Hz)


class StageClock:
    """Where the node's time goes after it wakes: nanoseconds per stage, lap by lap.

    Why: a prediction's latency is its sample's DDS delivery plus everything the node did
    after waking up until the prediction was published, the batch's earlier samples
    included. Each :meth:`lap` charges the time since the previous one to a stage, so
    the stages add up to the time since :meth:`restart` (``time.monotonic_ns``, the
    player's clock in ``bench/bench_serve.py``)."""

    def __init__(self) -> None:
        self.restart()

    def restart(self) -> None:
        """The node woke: every stage at 0."""
        self.woke_ns = self.last_ns = time.monotonic_ns()
        self.ns = dict.fromkeys(STAGES, 0)

    def lap(self, stage: str) -> None:
        """Charge the time since the last lap (or the restart) to ``stage``."""
        now = time.monotonic_ns()
        self.ns[stage] += now - self.last_ns
        self.last_ns = now


@dataclass(frozen=True)
class Answer:
    """One published prediction, timed (the latency benchmark's record)."""

    topic: str  # the sample that completed its tick: topic
    source_ns: int  # ... and DDS source timestamp
    woke_ns: int  # time.monotonic_ns() when the node woke to take that batch
    stages_ns: dict[str, int]  # the node's work since then, per stage (StageClock)
    done_ns: int  # time.monotonic_ns() once every message of the tick was published


def model_ingest(ingest: IngestParams, predictor: Predictor) -> IngestParams:
    """``ingest`` without the topics of the optional streams the model does not read.

    The node then neither decodes them (a depth image costs milliseconds) nor holds a tick
    back until they settle; the ticks' poses and command, and the streams the model reads,
    are the same. A model that reads a stream the topic map lacks is refused. The optional
    streams are the modalities of :mod:`hapticguide.registry`; a model reads those whose
    letter is one of its state groups."""
    unread = {}
    topics = ingest.topics.model_dump()
    for m in registry.modalities():
        stream, reads = m.key, m.letter in predictor.groups
        if reads and topics.get(stream) is None:
            raise ValueError(f"model {predictor.config.modality} reads {stream}, but "
                             f"the topic map (ingest.topics) has no {stream} topic")
        if not reads:
            unread[stream] = None
    return ingest.model_copy(update={"topics": ingest.topics.model_copy(update=unread)})


class LiveServer:
    """Readers, tick synchronisation, prediction and publication of one session."""

    def __init__(self, predictor: Predictor, ingest: IngestParams, bus: Bus, *,
                 plan: str = "recorded", record: McapRecorder | None = None,
                 view: FoxgloveView | None = None):
        if plan not in PLANS:
            raise ValueError(f"unknown robot plan {plan!r}; plans: {PLANS}")
        ingest = model_ingest(ingest, predictor)
        self.predictor, self.ingest, self.bus, self.plan = predictor, ingest, bus, plan
        self.record, self.view = record, view
        topics = {s: t for s, t in ingest.topics.model_dump().items() if t}
        #: topic -> the streams it carries (one topic may carry two: odometry)
        self.streams: dict[str, list[str]] = {}
        for stream, topic in topics.items():
            self.streams.setdefault(topic, []).append(stream)
        self.readers: dict[str, RawReader] = {}
        self.writers: dict[str, RawWriter] = {
            topic: bus.writer(topic, ros_type, schema_text(ros_type), keep_all=False)
            for topic, ros_type in output_topics(predictor.gaussian).items()}
        self.live = LiveSync(ingest)
        self.window: list[Tick] = []  # the last observed ticks and those not handled yet
        self.cursor = 0  # index in window of the next tick to handle
        self.outcomes: Counter[str] = Counter()
        self.received: Counter[str] = Counter()
        self.malformed: Counter[str] = Counter()
        self.unexpected: Counter[str] = Counter()  # "topic type" -> writers not read
        self.tick_seconds: list[float] = []  # handling and publishing, per tick
        self.clock = StageClock()
        #: per published prediction, the last ANSWERS_KEPT, for bench/bench_serve.py
        self.answered: deque[Answer] = deque(maxlen=ANSWERS_KEPT)
        self._frame_types = frame_types()
        self._arrived: list[np.ndarray] = []  # depth frames of this batch, to encode
        self._trigger: tuple[str, int] | None = None  # the sample being handled

    def poll(self, timeout_s: float) -> None:
        """Wait for data (at most ``timeout_s``), then handle everything that arrived."""
        self.bus.wait(timeout_s)
        self.clock.restart()
        for pub in self.bus.publications():
            self._discovered(pub)
        batch = [(ts, topic, data) for topic, reader in self.readers.items()
                 for ts, data in reader.take()]
        batch.sort(key=lambda b: b[0])  # publication order across topics
        self.clock.lap("take")
        for source_ns, topic, data in batch:
            self._sample(topic, source_ns, data)
        self._encode_arrived()

    def _encode_arrived(self) -> None:
        """Encode the batch's depth frames now that its ticks are handled, so that a tick
        using one finds its latent when it is predicted (:meth:`Predictor.latent`).

        Why: the VAE then runs between samples, not between a tick's last sample and its
        prediction (with the recorded plan always; with the hold plan unless the frame is
        that last sample, when :meth:`_tick` encodes it first). Causal: a frame is stamped
        before the ticks that use it, and its latent is its own."""
        if self.predictor.vae is not None:
            for frame in self._arrived:
                self.predictor.latent(frame)
        self._arrived.clear()

    def _discovered(self, pub: Publication) -> None:
        if pub.topic not in self.streams:
            return
        reader = self.readers.get(pub.topic)
        try:
            for stream in self.streams[pub.topic]:
                check_type(stream, pub.topic, pub.ros_type)
            if reader is not None and reader.ros_type != pub.ros_type:
                raise WireTypeError(f"topic {pub.topic} has writers of two types: "
                                    f"{reader.ros_type!r} (read) and {pub.ros_type!r}")
        except WireTypeError as err:
            key = f"{pub.topic} {pub.ros_type}"
            if not self.unexpected[key]:
                print(f"warning: {err}; its writers are counted, not read", file=sys.stderr)
            self.unexpected[key] += 1
            return
        if reader is None:
            self.readers[pub.topic] = self.bus.reader(pub.topic, pub.ros_type,
                                                      schema_text(pub.ros_type))
            if self.view is not None:
                self.view.add_topic(pub.topic, pub.ros_type)

    def _sample(self, topic: str, source_ns: int, data: bytes) -> None:
        self.received[topic] += 1
        ros_type = self.readers[topic].ros_type
        if self.view is not None:
            self.view.log(topic, source_ns, data)
        for stream in self.streams[topic]:
            try:
                if ros_type in self._frame_types:
                    stamp, mm = decode_frame(ros_type, data)
                    self.clock.lap("depth_decode")
                    value = downsample_frame(mm, tuple(self.ingest.depth_size))
                    self._arrived.append(value)
                    self.clock.lap("downsample")
                else:
                    stamp, value = decode_value(stream, ros_type, data)
                    self.clock.lap("decode")
            except SampleError as err:
                if not self.malformed[topic]:
                    print(f"warning: topic {topic}: malformed sample ({err}); counted, "
                          "not used", file=sys.stderr)
                self.malformed[topic] += 1
                return
            t = stamp if stamp is not None and self.ingest.time_source == "header" \
                else source_ns
            self._trigger = (topic, source_ns)
            ticks = self.live.add(stream, t, value)
            self.clock.lap("sync")
            for tick in ticks:
                self._tick(tick)

    def _tick(self, tick: Tick | None) -> None:
        """Queue ``tick``, then handle the ticks whose plan is known (all on None): with the
        recorded plan, those whose next ``pred_steps`` ticks have arrived; else at once."""
        if tick is not None:
            self.window.append(tick)
        wait = self.predictor.pred if self.plan == "recorded" and tick is not None else 0
        while len(self.window) - self.cursor > wait:
            start = time.perf_counter()
            frame = self.window[self.cursor].frame
            if self.predictor.vae is not None and frame is not None:
                self.predictor.latent(frame)  # if not encoded on arrival yet: timed apart
            self.clock.lap("vae")
            outcome, record = self._handle(self.cursor)
            self.clock.lap("network")
            self.outcomes[outcome] += 1
            records = [] if record is None else [{"index": 0, **record}]
            for topic, t_ns, data in replay_messages([self.window[self.cursor]], records,
                                                     self.predictor.tick_ns):
                self._publish(topic, t_ns, data)
            self.clock.lap("publish")
            self.tick_seconds.append(time.perf_counter() - start)
            if outcome == "predicted" and self._trigger is not None:
                self.answered.append(Answer(*self._trigger, self.clock.woke_ns,
                                            dict(self.clock.ns), self.clock.last_ns))
            self.cursor += 1
            while self.cursor > self.predictor.obs:
                self.window.pop(0)
                self.cursor -= 1

    def _handle(self, i: int) -> tuple[str, dict | None]:
        """Outcome and record of ``window[i]`` (as :func:`replay_tick`'s)."""
        if self.plan == "recorded":
            return replay_tick(self.predictor, self.window, i)
        tick, obs = self.window[i], self.predictor.obs
        not_ready = push(self.predictor, tick)
        if not_ready:
            return not_ready, None
        plan = hold_plan(tick, self.predictor.pred, 1 / self.predictor.tick_hz,
                         self.ingest.wheel_base_m)
        return "predicted", {"prediction": self.predictor.predict(plan), "true": None,
                             "observed": np.stack([k.human for k in self.window[i - obs + 1:
                                                                                 i + 1]])}

    def _publish(self, topic: str, t_ns: int, data: bytes) -> None:
        self.writers[topic].write(data)
        for sink in (self.record, self.view):
            if sink is not None:
                sink.log(topic, t_ns, data)

    def serve_until(self, stop: threading.Event, status_every_s: float) -> None:
        """Poll until ``stop`` is set, printing :meth:`status` every ``status_every_s``.

        Torch runs one thread here: a tick is one frame and one sequence, too little work
        to share, and a new thread's default team (one per core) costs tens of ms per VAE
        encoding whenever the cores are busy (measured: 1.9 ms with one thread, 126 ms
        with the default, on 2 loaded cores).

        What is alive when serving starts (the models, torch, NumPy: about 250 000
        objects) is moved out of the garbage collector's sight (``gc.freeze``): a full
        collection would otherwise walk them all, about 120 ms on this machine, on
        whatever tick it happened to hit."""
        torch.set_num_threads(1)
        gc.collect()
        gc.freeze()
        next_status = time.monotonic() + status_every_s
        while not stop.is_set():
            self.poll(0.1)
            if time.monotonic() >= next_status:
                print(self.status(), flush=True)
                next_status += status_every_s

    def status(self) -> str:
        """One line for the operator: ticks, predictions, drops by reason, last latency."""
        drops = {**self.live.dropped, **self.predictor.rejected, **self.predictor.breaks,
                 **{f"malformed {t}": n for t, n in self.malformed.items()},
                 **{f"unexpected type {k}": n for k, n in self.unexpected.items()},
                 **({"clock jump (sync)": self.live.clock_jumps} if self.live.clock_jumps
                    else {})}
        last = f"{self.tick_seconds[-1] * 1e3:.2f} ms" if self.tick_seconds else "none"
        return (f"status: {sum(self.received.values())} samples, "
                f"{sum(self.outcomes.values())} ticks, {self.outcomes['predicted']} predicted; "
                f"drops: {', '.join(f'{k} {n}' for k, n in drops.items()) or 'none'}; "
                f"last tick {last}")

    def finish(self) -> dict[str, Any]:
        """End of the session: take what is still queued, emit and handle the last ticks.

        Returns the summary: how every tick was used, the samples per topic (received,
        malformed, dropped by the live sync and why) and the handling time per tick.
        """
        self.poll(0)
        self._trigger = None  # what is left is answered because the session ended
        for tick in self.live.finish():
            self._tick(tick)
        self._tick(None)
        for writer in self.writers.values():
            writer.wait_for_acks(2.0)  # matched readers have every prediction
        ms = np.array(self.tick_seconds) * 1e3
        return {**accounting(self.outcomes, self.predictor),
                "received": dict(self.received), "malformed": dict(self.malformed),
                "unexpected_types": dict(self.unexpected),
                "dropped_samples": dict(self.live.dropped), "clock_jumps": self.live.clock_jumps,
                "types": {t: r.ros_type for t, r in self.readers.items()},
                "tick_ms_median": round(float(np.median(ms)), 3) if ms.size else None,
                "tick_ms_max": round(float(ms.max()), 3) if ms.size else None}


def run_serve(model: Path | str, ingest: IngestParams, *, vae: Path | str | None = None,
              plan: str = "recorded", record: Path | None = None,
              foxglove_port: int | None = None, domain_id: int = 0,
              stop: threading.Event | None = None,
              status_every_s: float = 5.0) -> dict[str, Any]:
    """Serve ``model`` until ``stop`` is set, or SIGINT/SIGTERM (in the main thread).

    ``plan``: one of :data:`PLANS`; ``record``: an MCAP of everything published;
    ``foxglove_port``: a Foxglove WebSocket server on 127.0.0.1 with the inputs and the
    predictions; ``status_every_s``: how often the status line is printed. Returns the
    summary of :meth:`LiveServer.finish`.
    """
    predictor = load_predictor(model, vae, ingest)
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    with ExitStack() as stack:
        topics = output_topics(predictor.gaussian)
        recorder = McapRecorder(record, topics) if record is not None else None
        view = FoxgloveView(topics, port=foxglove_port) if foxglove_port is not None else None
        for sink in (recorder, view):
            if sink is not None:
                stack.callback(sink.close)  # also when the node stops on an error
        server = LiveServer(predictor, ingest, Bus(domain_id), plan=plan, record=recorder,
                            view=view)
        print(f"serving {predictor.config.modality} on DDS domain {domain_id}: "
              f"{sorted(server.streams)} -> {sorted(topics)}"
              + (f"; Foxglove on ws://127.0.0.1:{view.port}" if view else ""), flush=True)
        server.serve_until(stop, status_every_s)
        summary = server.finish()
        if recorder is not None:
            recorder.metadata = {k: v if isinstance(v, str) else json.dumps(v)
                                 for k, v in summary.items()}
    return summary
