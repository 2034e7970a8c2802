"""The benchmark scripts under ``bench/``: every one runs, measures, and fails when it cannot.

Why: a benchmark that reads pipeline outputs rots silently. ``bench_predict.py`` looked for
checkpoints under a layout the ``train`` stage had stopped writing, listed every variant as
skipped and exited 0, for as long as nobody read its results file. Here each script runs
its ``--smoke`` mode (``bench/results_file.py``: tiny sizes, inputs built in a temporary
folder, figures written to ``tmp_path``, never to ``bench/results/``) and must exit 0 with
positive figures and nothing skipped; the scripts that read pipeline outputs must exit
non-zero, writing nothing, in a workspace that has none.

The smoke runs run as ``bench/run_all.py --smoke`` runs them (its command line and
environment: one numba thread, an MLflow store of their own), each in its own process
(their thread settings, MLflow tracking URI and worker pools stay out of this one), two
at a time: most of a smoke run is start-up on one core. Every results file carries its
provenance (``bench/results_file.py``), and the README's table is written from the files
(``run_all.write_table``). The empty-workspace runs stop before any of that, so they call
the scripts' ``main`` here, sparing three interpreter start-ups.
"""

from __future__ import annotations

import importlib
import json
import sys
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

from hapticguide.config import load_params

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "bench"
PARAMS = ROOT / "params.yaml"
TIMEOUT_S = 300
sys.path.insert(0, str(BENCH))  # the scripts' modules, as running one finds them
import results_file  # noqa: E402
import run_all  # noqa: E402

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


def test_every_bench_script_has_a_smoke_case_and_runs_in_run_all() -> None:
    scripts = {p.stem for p in BENCH.glob("bench_*.py")}
    assert scripts == set(FIGURES) == {Path(b.script).stem for b in run_all.BENCHES}
    assert {b.results for b in run_all.BENCHES} >= {p.name for p in (BENCH / "results").glob(
        "*.json")}  # every committed results file is rerun


def _smoke(script: str, root: Path) -> Run:
    """``script``'s smoke run, as ``run_all.py --smoke`` runs it (its MLflow store, a
    guard: no smoke run may open the project's, in the run's own folder)."""
    bench = next(b for b in run_all.BENCHES if b.script == f"{script}.py")
    out = root / script / "results.json"
    proc = run_all.run_bench(bench, str(PARAMS), out, smoke=True, timeout_s=TIMEOUT_S)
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
    assert_provenance(figures["provenance"])


def assert_provenance(p: dict[str, Any]) -> None:
    """Commit, parameters, CPU, threads, load and sgemm of a results file."""
    if (ROOT / ".git").exists():  # else (an unpacked archive) the reason git gave
        assert len(p["git"]["commit"]) == 40 and isinstance(p["git"]["dirty"], bool)
    else:
        assert p["git"]["commit"] is None and p["git"]["error"]
    assert len(p["params"]["sha256"]) == 64 and p["params"]["sections"]
    assert all(isinstance(v, dict) for v in p["params"]["sections"].values())
    assert p["cpu_model"] and p["cpu_count"] >= 1
    assert p["torch_threads"] and set(p["sgemm_1024_gflops"]) == {
        str(t) for t in p["torch_threads"]}
    assert all(g > 0 for g in p["sgemm_1024_gflops"].values())
    assert set(p["load_1min"]) == {"before", "after"} and p["wall_s"] >= 0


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


# --- the shared command line and results files ----------------------------------------------


def test_smoke_figures_never_go_to_bench_results() -> None:
    ap = results_file.bench_parser("A benchmark.")
    args = results_file.parse(ap, ["--smoke"], "x")
    assert args.out == results_file.SMOKE_DIR / "x.json"
    assert results_file.parse(ap, [], "x").out == BENCH / "results" / "x.json"
    with pytest.raises(SystemExit) as err:
        results_file.parse(ap, ["--smoke", "--out", str(BENCH / "results" / "x.json")], "x")
    assert err.value.code == 2


def write_figures(figures: dict[str, Any], out: Path, *options: str) -> dict[str, Any]:
    """``figures`` written as a script writes them; what the file holds."""
    args = results_file.parse(results_file.bench_parser("A benchmark."),
                              ["--params", str(PARAMS), "--out", str(out), *options], "x")
    results_file.write_results(figures, args, load_params(PARAMS), ("sim", "train"),
                               threads=(1, 2))
    return json.loads(out.read_text())


def test_results_carry_their_provenance_and_smoke_results_say_so(tmp_path: Path) -> None:
    smoke = write_figures({"a": 1}, tmp_path / "r.json", "--smoke")
    assert smoke.keys() == {"smoke", "a", "provenance"} and smoke["smoke"] is True
    full = write_figures({"a": 1}, tmp_path / "f.json")
    assert full.keys() == {"a", "provenance"}
    p = full["provenance"]
    assert_provenance(p)
    assert p["torch_threads"] == [1, 2] and set(p["params"]["sections"]) == {"sim", "train"}
    assert p["params"]["sections"]["train"]["seeds"] == load_params(PARAMS).train.seeds


def test_counts_must_be_positive() -> None:
    ap = results_file.bench_parser("A benchmark.")
    ap.add_argument("--files", type=results_file.positive_int, default=1)
    with pytest.raises(SystemExit):
        results_file.parse(ap, ["--files", "0"], "x")


# --- the README's table -----------------------------------------------------------------------


def test_the_readme_table_is_written_from_the_results_files(tmp_path: Path) -> None:
    """One row per results file there is, in ``run_all.BENCHES`` order, with its headline
    figures and provenance; a file without provenance or of an older format says so; the
    README outside the markers is left as it was, and a second write changes nothing."""
    results = tmp_path / "results"
    serve = {"variants": {"R+D": {"hold": {"p50_ms": 2.12, "p99_ms": 7.96}}},
             "target_p99_ms": 10.0}
    write_figures(serve, results / "serve.json")
    (results / "adapt.json").write_text(json.dumps(
        {"median_s": 0.41, "max_s": 1.45, "target_s": 2.0, "adopted_share": 0.94}))
    (results / "vae.json").write_text(json.dumps({"nhwc": {}}))  # before a rename, say
    readme = tmp_path / "README.md"
    readme.write_text(f"# T\n\n## Benchmarks\n\ntext\n\n{run_all.START}\nstale rows\n"
                      f"{run_all.END}\n\n## Layout\n")
    run_all.write_table(readme, results)
    text = readme.read_text()
    assert text.startswith("# T\n\n## Benchmarks\n\ntext\n\n") and \
        text.endswith(f"{run_all.END}\n\n## Layout\n") and "stale rows" not in text
    rows = [r for r in text.splitlines() if r.startswith("| `")]
    assert [r.split("`")[1] for r in rows] == ["vae.json", "serve.json", "adapt.json"]
    vae, serve_row, adapt = rows
    assert "(an older format: rerun)" in vae and "no provenance: rerun" in vae
    assert "R+D hold 2.1 / 8.0" in serve_row and "(target p99 10)" in serve_row
    commit = json.loads((results / "serve.json").read_text())["provenance"]["git"]["commit"]
    assert f"`{(commit or '?')[:7]}" in serve_row and "GFLOP/s on 1" in serve_row
    assert "median 0.41 s, max 1.45 s (target 2 s); adopted 94%" in adapt
    assert "no provenance: rerun" in adapt
    run_all.write_table(readme, results)
    assert readme.read_text() == text
    readme.write_text("# no markers\n")
    with pytest.raises(SystemExit, match="needs one"):
        run_all.write_table(readme, results)


def test_run_all_refuses_unknown_benchmarks() -> None:
    with pytest.raises(SystemExit) as err:
        run_all.main(["--smoke", "--only", "serve,nope"])
    assert err.value.code == 2
