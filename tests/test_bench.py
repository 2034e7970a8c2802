"""The benchmark scripts under ``bench/``: every one runs, measures, and fails when it cannot.

Why: a benchmark that reads pipeline outputs rots silently. ``bench_predict.py`` looked for
checkpoints under a layout the ``train`` stage had stopped writing, listed every variant as
skipped and exited 0, for as long as nobody read its results file. Here each script runs
its ``--smoke`` mode (``bench/results_file.py``: tiny sizes, inputs built in a temporary
folder, figures written to ``tmp_path``, never to ``bench/results/``) and must exit 0 with
positive figures and nothing skipped; the scripts that read pipeline outputs must exit
non-zero, writing nothing, in a workspace that has none.

The smoke runs run as a user runs them, ``python bench/<script>.py``, each in its own
process (their thread settings, MLflow tracking URI and worker pools stay out of this
one), two at a time: most of a smoke run is start-up on one core. One numba thread: the
smoke figures mean nothing, and the compiled loops' OpenMP threads stall for seconds when
another process keeps the cores busy. The empty-workspace runs stop before any of that,
so they call the scripts' ``main`` here, sparing three interpreter start-ups.
"""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "bench"
PARAMS = ROOT / "params.yaml"
TIMEOUT_S = 300

#: per script: figures that must be positive numbers (``*``: every key at that level)
FIGURES: dict[str, tuple[str, ...]] = {
    "bench_adapt": ("median_s", "max_s", "runs.*.seconds", "runs.*.train_windows"),
    "bench_batch": ("runs.*.stage_seconds", "runs.*.mean_best_val_loss"),
    "bench_depth_visibility": ("frames", "foot_pixels_per_frame_640x480",
                               "sizes.*.vae_epoch_s_64_frames"),
    "bench_predict": ("variants.*.ticks_timed", "variants.*.median_us", "variants.*.p99_us",
                      "variants.*.gru_kernel_median_us"),
    "bench_serve": ("variants.*.*.predictions_timed", "variants.*.*.p50_ms",
                    "variants.*.*.p99_ms"),
    "bench_simulate": ("depth_frames_per_s_one_core", "timed_sessions", "sessions_per_minute",
                       "mean_session_mib", "default_profile.projected_wall_s"),
    "bench_sync": ("messages", "depth_frames", "raw_read.mb_per_s", "sync_1_worker.mb_per_s",
                   "sync_2_workers.s", "memory_10min_session.peak_rss_mib"),
    "bench_train": ("training.reference_eager_batch128.windows_per_s",
                    "training.stacked.*.model_windows_per_s", "sgemm_1024_gflops_same_threads",
                    "inference_batch1_one_thread.*.median_us", "stage_startup_s",
                    "paper_profile_projection.gru_training_hours"),
    "bench_vae": ("nchw.frames_per_s", "nhwc.frames_per_s", "nhwc_speedup"),
}
#: the scripts that read pipeline outputs: without them they must measure nothing
NEEDS_PIPELINE = ("bench_adapt", "bench_batch", "bench_predict")
#: every variant of ``train.modalities`` must be timed (none skipped)
PREDICT_VARIANTS = {"R", "R+H", "R+D", "R+H+D"}


@dataclass(frozen=True)
class Run:
    """What a smoke run did."""

    rc: int
    output: str
    out: Path

    def figures(self) -> dict[str, Any]:
        assert self.out.is_file(), self.output
        return json.loads(self.out.read_text())


def test_every_bench_script_has_a_smoke_case() -> None:
    scripts = {p.stem for p in BENCH.glob("bench_*.py")}
    assert scripts == set(FIGURES)


def _smoke(script: str, root: Path) -> Run:
    out = root / script / "results.json"
    env = {**os.environ, "MLFLOW_DISABLE_TELEMETRY": "true", "NUMBA_NUM_THREADS": "1",
           # a guard: no smoke run may open the project's store
           "MLFLOW_TRACKING_URI": f"sqlite:///{root}/guard-{script}.db"}
    proc = subprocess.run([sys.executable, str(BENCH / f"{script}.py"), "--smoke",
                           "--params", str(PARAMS), "--out", str(out)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=TIMEOUT_S)
    return Run(proc.returncode, proc.stdout[-3000:] + proc.stderr[-3000:], out)


@pytest.fixture(scope="module")
def smoke_runs(request: pytest.FixtureRequest,
               tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Future[Run]]]:
    """The selected scripts' smoke runs, started at once, two at a time: script -> run."""
    selected = {item.callspec.params["script"] for item in request.session.items
                if item.module is request.module and hasattr(item, "callspec")
                and item.originalname == "test_smoke_run_measures"}
    root = tmp_path_factory.mktemp("bench")
    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = {s: pool.submit(_smoke, s, root) for s in FIGURES if s in selected}
        yield futures
        for f in futures.values():
            f.cancel()


def _values(figures: Any, path: str) -> list[tuple[str, Any]]:
    """The values at dotted ``path`` (``*``: every key or item), with their full paths."""
    found = [("", figures)]
    for key in path.split("."):
        nxt = []
        for where, node in found:
            if key == "*":
                items = node.items() if isinstance(node, dict) else enumerate(node)
                nxt += [(f"{where}.{k}", v) for k, v in items]
            else:
                nxt.append((f"{where}.{key}", node[key]))
        found = nxt
    return found


def _skipped(node: Any) -> bool:
    if isinstance(node, dict):
        return "skipped" in node or any(_skipped(v) for v in node.values())
    return isinstance(node, list) and any(_skipped(v) for v in node)


@pytest.mark.parametrize("script", FIGURES)
def test_smoke_run_measures(script: str, smoke_runs: dict[str, Future[Run]]) -> None:
    run = smoke_runs[script].result()
    assert run.rc == 0, run.output
    figures = run.figures()
    assert figures["smoke"] is True
    assert not _skipped(figures), figures
    for path in FIGURES[script]:
        values = _values(figures, path)
        assert values, path
        for where, value in values:
            assert isinstance(value, int | float) and value > 0, (where, value)
    if script == "bench_predict":
        assert set(figures["variants"]) == PREDICT_VARIANTS
    if script == "bench_serve":
        assert set(figures["variants"]) == {"R", "R+D"}


@pytest.fixture
def bench(monkeypatch: pytest.MonkeyPatch) -> Callable[[str], ModuleType]:
    """Imports a script of ``bench/`` as a module, as running it would find its helpers."""
    monkeypatch.syspath_prepend(str(BENCH))
    return importlib.import_module


@pytest.mark.parametrize("script", NEEDS_PIPELINE)
def test_nothing_to_measure_exits_non_zero(script: str, bench: Callable[[str], ModuleType],
                                           tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    """In a workspace without pipeline outputs: a reason, status 1, no results file."""
    monkeypatch.chdir(tmp_path)  # params.yaml's relative paths lead nowhere
    out = tmp_path / "results.json"
    with pytest.raises(SystemExit) as err:
        bench(script).main(["--params", str(PARAMS), "--out", str(out)])
    assert isinstance(err.value.code, str)  # what Python prints, exiting with status 1
    assert "measured nothing, no results written" in err.value.code
    assert not out.exists()


# --- the shared command line ------------------------------------------------------------------


@pytest.fixture
def results_file(bench: Callable[[str], ModuleType]) -> ModuleType:
    return bench("results_file")


def test_smoke_figures_never_go_to_bench_results(results_file: ModuleType) -> None:
    ap = results_file.bench_parser("A benchmark.")
    args = results_file.parse(ap, ["--smoke"], "x")
    assert args.out == results_file.SMOKE_DIR / "x.json"
    assert results_file.parse(ap, [], "x").out == BENCH / "results" / "x.json"
    with pytest.raises(SystemExit) as err:
        results_file.parse(ap, ["--smoke", "--out", str(BENCH / "results" / "x.json")], "x")
    assert err.value.code == 2


def test_smoke_results_say_so(results_file: ModuleType, tmp_path: Path) -> None:
    results_file.write_results({"a": 1}, tmp_path / "r.json", smoke=True)
    assert json.loads((tmp_path / "r.json").read_text()) == {"smoke": True, "a": 1}
    results_file.write_results({"a": 1}, tmp_path / "f.json")
    assert json.loads((tmp_path / "f.json").read_text()) == {"a": 1}


def test_counts_must_be_positive(results_file: ModuleType) -> None:
    ap = results_file.bench_parser("A benchmark.")
    ap.add_argument("--files", type=results_file.positive_int, default=1)
    with pytest.raises(SystemExit):
        results_file.parse(ap, ["--files", "0"], "x")
