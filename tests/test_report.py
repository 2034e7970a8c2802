"""Report stage: metric helpers on hand-made cases, paired tests, and the report end to end."""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from figures import assert_drawn
from test_windows import OBS, PRED, synced_table, write_session

from hapticguide import registry
from hapticguide.config import Params
from hapticguide.data.predictions import (
    Predictions,
    prediction_path,
    read_predictions,
    write_predictions,
)
from hapticguide.data.windows import build_windows, load_windows, window_arrays
from hapticguide.evaluation import report as rp
from hapticguide.evaluation import report_figures as rf
from hapticguide.evaluation import verdicts as vd
from hapticguide.evaluation.metrics import (
    METRIC_NAMES,
    angle_errors_deg,
    bootstrap_mean_ci,
    displacement_errors,
    horizon_errors,
    paired_sign_flip_test,
    summarize,
    wilcoxon_p,
    window_errors,
)
from hapticguide.evaluation.unseen_participants import participant_rows, participants_markdown
from hapticguide.pipeline import report as report_stage
from hapticguide.pipeline.stage_identity import train_stage
from hapticguide.sim.calibration import calibration_markdown

# --- metric functions on hand-computed cases ------------------------------------------------


def poses(xy_yaw: list[list[tuple[float, float, float]]]) -> np.ndarray:
    return np.asarray(xy_yaw, dtype=float)


def test_angle_error_wraps_at_180_degrees() -> None:
    pred = poses([[(0, 0, np.radians(179.0))]])
    true = poses([[(0, 0, np.radians(-179.0))]])
    assert angle_errors_deg(pred, true)[0, 0] == pytest.approx(2.0)
    assert angle_errors_deg(true, pred)[0, 0] == pytest.approx(2.0)
    # a full turn apart is no error, half a turn is the maximum
    assert angle_errors_deg(poses([[(0, 0, 3 * np.pi)]]), poses([[(0, 0, np.pi)]]))[0, 0] \
        == pytest.approx(0.0, abs=1e-9)
    assert angle_errors_deg(poses([[(0, 0, np.pi / 2)]]),
                            poses([[(0, 0, -np.pi / 2)]]))[0, 0] == pytest.approx(180.0)


def test_summarize_single_window_by_hand() -> None:
    pred = poses([[(0, 0, 0.0), (3, 4, np.radians(10)), (1, 0, np.radians(-30))]])
    true = poses([[(0, 0, 0.0), (0, 0, 0.0), (0, 0, np.radians(20))]])
    np.testing.assert_allclose(displacement_errors(pred, true), [[0, 5, 1]])
    m = summarize(pred, true)
    assert m["MDE"] == pytest.approx(2.0)  # (0 + 5 + 1) / 3
    assert m["FDE"] == pytest.approx(1.0)
    assert m["MAE"] == pytest.approx((0 + 10 + 50) / 3)
    assert m["FAE"] == pytest.approx(50.0)


def test_fde_and_fae_use_only_the_last_step() -> None:
    rng = np.random.default_rng(0)
    true = rng.normal(size=(5, PRED, 3))
    pred = true.copy()
    pred[:, -1, 0] += 0.3
    pred[:, -1, 2] += np.radians(4)
    base = summarize(pred, true)
    assert base["FDE"] == pytest.approx(0.3) and base["FAE"] == pytest.approx(4.0)
    noisy = pred.copy()
    noisy[:, :-1] += rng.normal(size=(5, PRED - 1, 3))  # every step but the last
    changed = summarize(noisy, true)
    assert changed["FDE"] == pytest.approx(base["FDE"])
    assert changed["FAE"] == pytest.approx(base["FAE"])
    assert changed["MDE"] > base["MDE"]


def test_horizon_and_window_errors_agree_with_summarize() -> None:
    rng = np.random.default_rng(1)
    true = rng.normal(size=(7, PRED, 3))
    pred = true + rng.normal(scale=0.1, size=true.shape)
    s = summarize(pred, true)
    h = horizon_errors(pred, true)
    w = window_errors(pred, true)
    assert h["DE_m"].shape == h["AE_deg"].shape == (PRED,)
    assert h["DE_m"].mean() == pytest.approx(s["MDE"]) and h["DE_m"][-1] == pytest.approx(s["FDE"])
    assert h["AE_deg"].mean() == pytest.approx(s["MAE"])
    for k in METRIC_NAMES:
        assert w[k].shape == (7,) and w[k].mean() == pytest.approx(s[k])


# --- paired tests ------------------------------------------------------------------------


def test_sign_flip_exact_p_by_hand() -> None:
    # 5 clusters all +1: only the all-plus and all-minus patterns reach |mean| = 1
    assert paired_sign_flip_test(np.ones(5)) == pytest.approx(2 / 32)
    # windows of one cluster flip together: 10 windows in 2 clusters -> 2 of 4 patterns
    assert paired_sign_flip_test(np.ones(10), np.repeat(["a", "b"], 5)) == pytest.approx(0.5)
    assert paired_sign_flip_test(np.zeros(30)) == 1.0


def test_paired_tests_detect_an_offset_and_not_identical_methods() -> None:
    rng = np.random.default_rng(2)
    n, sessions = 240, 12
    groups = np.repeat([f"s{i}" for i in range(sessions)], n // sessions)
    true = rng.normal(size=(n, PRED, 3))
    a = true + rng.normal(scale=0.02, size=true.shape)
    b = a.copy()
    b[..., 0] += 0.05  # method B = method A shifted 5 cm
    diff = window_errors(b, true)["MDE"] - window_errors(a, true)["MDE"]
    assert diff.mean() > 0.02
    p = paired_sign_flip_test(diff, groups)
    assert p <= 2 / 2 ** sessions + 1e-12  # exact: nothing beats the observed signs
    lo, hi = bootstrap_mean_ci(diff, groups)
    assert 0 < lo <= diff.mean() <= hi
    assert wilcoxon_p(diff) < 1e-6
    # Monte Carlo branch (more clusters than the exact limit): p is (1 + 0) / (1 + n_perm)
    assert paired_sign_flip_test(diff, n_perm=999) == pytest.approx(1 / 1000)

    same = window_errors(a, true)["MDE"] - window_errors(a, true)["MDE"]
    assert paired_sign_flip_test(same, groups) == 1.0
    assert wilcoxon_p(same) == 1.0
    assert bootstrap_mean_ci(same, groups) == (0.0, 0.0)

    # a null difference (symmetric noise, no offset) is not significant
    null = rng.normal(scale=0.01, size=n)
    assert paired_sign_flip_test(null, groups) > 0.05
    lo, hi = bootstrap_mean_ci(null, groups)
    assert lo < 0 < hi


def test_paired_test_is_seeded() -> None:
    d = np.random.default_rng(3).normal(0.001, 0.01, 500)
    assert paired_sign_flip_test(d, n_perm=500, seed=4) == paired_sign_flip_test(
        d, n_perm=500, seed=4)
    assert bootstrap_mean_ci(d, seed=4) == bootstrap_mean_ci(d, seed=4)
    with pytest.raises(ValueError, match="NaN"):
        paired_sign_flip_test(np.array([0.1, np.nan]))


# --- the report end to end on synthetic files -----------------------------------------------

NOISE = {"delayed_robot": 0.06, "R": 0.03, "RHD": 0.02}  # RHD best everywhere
SESSIONS = {"p01": 4, "p02": 4}
TICKS = 45  # 45 - 4 history - 20 + 1 = 22 windows per session


def walk(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A robot walking a smooth curve and a person 0.6 m behind it."""
    rng = np.random.default_rng(seed)
    yaw = np.cumsum(rng.normal(0, 0.08, n)) + rng.uniform(-np.pi, np.pi)
    step = np.column_stack([np.cos(yaw), np.sin(yaw)]) * 0.4 / 4
    robot = np.column_stack([np.cumsum(step, axis=0) + 3.0, yaw])
    human = robot.copy()
    human[:, :2] -= 0.6 * np.column_stack([np.cos(yaw), np.sin(yaw)])
    return robot, human


def method_predictions(wa, method: str, fold: int, rows: np.ndarray) -> Predictions:
    rng = np.random.default_rng([fold, len(method), sum(map(ord, method))])
    true = wa.human_world[rows, OBS:]
    pred = true + rng.normal(scale=NOISE[method], size=true.shape) * [1, 1, 0.5]
    return Predictions(protocol="seen", fold=fold, method=method,
                       participant=wa.participant[rows], session=wa.session[rows],
                       start_t_ns=wa.start_t_ns[rows], t_ns=wa.t_ns[rows, OBS:],
                       pred=pred, true=true)


@pytest.fixture(scope="module")
def world(real_params: Params, tiny_run, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Window shards of 2 x 4 sessions, predictions of 3 methods x 2 folds, one report (with
    the tiny simulated profile's calibration figures)."""
    root = tmp_path_factory.mktemp("report")
    seed = 0
    for p, n in SESSIONS.items():
        for s in range(n):
            robot, human = walk(TICKS, seed)
            seed += 1
            write_session(root / "synced", synced_table(p, f"s{s:03d}", robot, human))
    wp = real_params.windows.model_copy(update={
        "synced_dir": str(root / "synced"), "out_dir": str(root / "windows")})
    build_windows(wp)
    wa = window_arrays(load_windows(wp.out_dir))
    pred_dir = root / "pred"
    written: dict[tuple[str, int], Predictions] = {}
    for fold in (0, 1):  # fold 0 tests sessions s000/s001, fold 1 s002/s003
        rows = np.flatnonzero(np.isin(wa.session, ["s000", "s001"] if fold == 0
                                      else ["s002", "s003"]))
        for method in NOISE:
            p = method_predictions(wa, method, fold, rows)
            write_predictions(p, pred_dir)
            written[(method, fold)] = p
    params = real_params.model_copy(update={
        "windows": wp, "calibration": tiny_run[0].calibration,
        "train": real_params.train.model_copy(update={"predictions_dir": str(pred_dir)})})
    out = root / "reports"
    summary = report_stage.run_report(params, out, track=False)
    return {"root": root, "params": params, "written": written, "out": out,
            "summary": summary, "wa": wa}


def test_sim_calibration_page_has_the_figures_and_the_probes(world: dict) -> None:
    text = (world["out"] / "sim_calibration.md").read_text()
    cal = json.loads(Path(world["params"].calibration.report_json).read_text())
    for p in ("all", *cal["participants"]):
        assert f"| {p} | {cal['participants'].get(p, cal['overall'])['sessions']} |" in text
    assert f"{cal['overall']['intrinsic_spread_m']:.3f}" in text
    assert "no ridge predictions of the variants" in text  # this world has no ridge
    probe = {"window_dMDE_m": -0.0021, "ci95_low": -0.003, "ci95_high": -0.001,
             "p_sign_flip": 0.0004, "verdict": "better", "sessions": 8}
    page = calibration_markdown(cal, {"seen": {"ridge_RH_vs_ridge_R": probe}})
    assert "| seen | R + P + H | -0.0021 | [-0.0030, -0.0010] | 0.0004 | better | 8 |" in page
    assert "no ridge predictions" not in page


def test_report_without_calibration_figures_says_so(world: dict, tmp_path: Path) -> None:
    params = world["params"].model_copy(update={"calibration": world["params"].calibration
                                                .model_copy(update={"report_json": str(
                                                    tmp_path / "absent.json")})})
    s = report_stage.run_report(params, tmp_path / "rep", track=False, trajectories=False)
    assert any(k.startswith("sim_calibration.md: no calibration figures") for k in s["skipped"])
    assert not (tmp_path / "rep" / "sim_calibration.md").exists()


def test_report_recomputes_summarize_from_the_files(world: dict) -> None:
    metrics = json.loads((world["out"] / "metrics.json").read_text())
    for method in NOISE:
        per_fold = [summarize(world["written"][(method, k)].pred,
                              world["written"][(method, k)].true) for k in (0, 1)]
        entry = metrics["seen"][method]
        for m in METRIC_NAMES:
            vals = [f[m] for f in per_fold]
            assert entry[m]["mean"] == pytest.approx(np.mean(vals), rel=1e-12)
            assert entry[m]["std"] == pytest.approx(np.std(vals), rel=1e-9)
        assert entry["folds"] == 2
        assert entry["windows"] == sum(len(world["written"][(method, k)].start_t_ns)
                                       for k in (0, 1)) == len(world["wa"])
    per_fold = pd.read_csv(world["out"] / "metrics_per_fold.csv")
    assert len(per_fold) == 6 and set(per_fold["fold"]) == {0, 1}
    row = per_fold[(per_fold["method"] == "R") & (per_fold["fold"] == 1)].iloc[0]
    assert row["MDE"] == pytest.approx(summarize(world["written"][("R", 1)].pred,
                                                 world["written"][("R", 1)].true)["MDE"])


def test_metrics_json_layout(world: dict) -> None:
    metrics = json.loads((world["out"] / "metrics.json").read_text())
    assert set(metrics) == {"seen", "ablation", "ratios"}
    assert list(metrics["seen"]) == ["delayed_robot", "R", "RHD"]  # the paper's order
    for entry in metrics["seen"].values():
        assert set(entry) == {"MDE", "FDE", "MAE", "FAE", "folds", "seeds", "windows"}
        assert entry["seeds"] == 1
        assert all(set(entry[m]) == {"mean", "std", "seed_sd"} for m in METRIC_NAMES)
        assert entry["MDE"]["seed_sd"] == 0.0  # these files carry no seed: deterministic
    abl = metrics["ablation"]["seen"]
    assert set(abl) == {"RHD_vs_R", "R_vs_delayed_robot"}  # RH/RD were not run
    r = abl["RHD_vs_R"]
    assert {"folds", "windows", "unmatched", "sessions", "dMDE", "dFDE", "window_dMDE_m",
            "ci95_low", "ci95_high", "p_sign_flip", "p_wilcoxon", "seeds", "seed_sd_dMDE_m",
            "verdict"} <= set(r)
    assert r["folds"] == 2 and r["windows"] == len(world["wa"]) and r["unmatched"] == 0
    assert r["sessions"] == 8
    assert r["dMDE"]["mean"] < 0 and r["ci95_high"] < 0 and r["verdict"] == "better"
    assert r["p_sign_flip"] == pytest.approx(2 / 2 ** 8)  # exact, 8 sessions
    assert world["summary"]["metrics"] == metrics


def test_tables_bold_best_and_dash_for_missing(world: dict) -> None:
    t1 = (world["out"] / "table1.md").read_text()
    ours, paper = t1.split("## The paper's Table I")
    rows = {line.split("|")[1].strip(): line for line in ours.splitlines()
            if line.startswith("| ") and not line.startswith(("| Method", "| ---"))}
    assert list(rows) == [rp.label(m) for m in rp.method_order()]
    for missing in ("RH", "RD", "const_velocity", "const_relative"):
        assert rows[rp.label(missing)].count("—") == 6
    best = rows["R+H+D"]
    assert best.count("**") == 8  # all four metric columns bold
    assert "**" not in rows["R"] and "**" not in rows["Baseline (delayed robot)"]
    assert re.search(r"\d\.\d{4} ± \d\.\d{4}", rows["R"]) and "2 (" in rows["R"]
    assert "simulated" in ours and "private recordings" in paper
    assert "| R+D | 0.0420 | **0.0574** | 4.112 | **5.685** |" in paper
    t2 = (world["out"] / "table2.md").read_text()  # no unseen files: every row a dash
    ours2, paper2 = t2.split("## The paper's Table II")
    assert ours2.count("| — | — | — | — | — | — |") == len(rp.method_order())
    assert "| R+H | **0.0493** | 0.0700 | 4.936 | 7.054 |" in paper2
    abl = (world["out"] / "ablation.md").read_text()
    assert "R+H+D vs R" in abl and "better" in abl


def test_format_table_ties_and_partial_folds() -> None:
    def entry(mde: float, folds: int = 3) -> dict:
        return {**{m: {"mean": mde, "std": 0.001, "seed_sd": 0.0005} for m in METRIC_NAMES},
                "folds": folds, "windows": 10, "seeds": 3}

    text = rp.format_table({"R": entry(0.04), "RH": entry(0.04), "RD": entry(0.05, 2)})
    lines = {line.split("|")[1].strip(): line for line in text.splitlines()[2:]}
    assert lines["R"].count("**") == 8 and lines["R+H"].count("**") == 8  # tie: both bold
    assert "**" not in lines["R+D"] and "2 † (10)" in lines["R+D"]
    assert lines["Baseline (delayed robot)"].count("—") == 6
    assert "| 3 (0.0005) |" in lines["R"]


def test_horizon_plots_and_csv(world: dict) -> None:
    plots = world["out"] / "plots"
    assert_drawn(plots / "horizon_seen.png", hues=len(NOISE))  # one curve per method
    assert_drawn(plots / "trajectories_seen.png", hues=2)
    long = pd.read_csv(plots / "horizon_seen.csv")
    assert list(long.columns[:4]) == ["method", "step", "DE_m", "AE_deg"]
    assert long.groupby("method")["step"].apply(sorted).to_dict() == {
        m: list(range(1, PRED + 1)) for m in NOISE}
    metrics = json.loads((world["out"] / "metrics.json").read_text())["seen"]
    for m in NOISE:
        d = long[long["method"] == m].sort_values("step")
        assert d["DE_m"].mean() == pytest.approx(metrics[m]["MDE"]["mean"])
        assert d["DE_m"].iloc[-1] == pytest.approx(metrics[m]["FDE"]["mean"])
        assert d["AE_deg"].mean() == pytest.approx(metrics[m]["MAE"]["mean"])
    wide = pd.read_csv(plots / "horizon_seen_DE_m.csv")
    assert list(wide.columns) == ["step", *(rp.plot_names()[m] for m in rp.method_order())]
    assert len(wide) == PRED and wide["R+H"].isna().all()
    np.testing.assert_allclose(wide["R"], long[long["method"] == "R"]["DE_m"])
    assert (plots / "horizon_seen_AE_deg.csv").stat().st_size > 0
    assert not list(world["out"].rglob("*.tmp"))


def test_trajectory_windows_are_seeded_and_in_every_method(world: dict) -> None:
    traj = world["summary"]["trajectories"]["seen"]
    assert traj["fold"] == 0 and traj["methods"] == ["delayed_robot", "R", "RHD"]
    assert len(traj["windows"]) == rf.N_TRAJECTORIES
    keys = {(w["participant"], w["session"], w["start_t_ns"]) for w in traj["windows"]}
    for m in NOISE:
        p = world["written"][(m, 0)]
        have = set(zip(p.participant, p.session, p.start_t_ns.tolist(), strict=True))
        assert keys <= have
    assert len({k[:2] for k in keys}) == len(keys)  # one window per session
    evals = rp.evaluate_predictions(world["params"].train.predictions_dir)["seen"]
    a = rf.choose_windows(evals, 4, seed=0)
    b = rf.choose_windows(evals, 4, seed=0)
    assert a[0] == b[0] and a[2].equals(b[2])


def seed_files(world: dict, tmp_path: Path, offset: float | None = 0.01) -> Path:
    """The world's R predictions as two seeds, the second ``offset`` m off in x, per fold
    (``offset=None``: one seed only)."""
    dst = tmp_path / "pred"
    shutil.copytree(world["params"].train.predictions_dir, dst)
    for k in (0, 1):
        r = world["written"][("R", k)]
        prediction_path(dst, "seen", "R", k).unlink()
        write_predictions(replace(r, seed=1), dst)
        if offset is not None:
            write_predictions(replace(r, seed=2, pred=r.pred + np.array([offset, 0.0, 0.0])),
                              dst)
    return dst


def test_seeds_are_averaged_per_window_within_each_fold(world: dict, tmp_path: Path) -> None:
    dst = seed_files(world, tmp_path)
    evals = rp.evaluate_predictions(dst)["seen"]
    for k in (0, 1):
        ev = evals["R"][k]
        seeds = [rp.evaluate_file(prediction_path(dst, "seen", "R", k, s)) for s in (1, 2)]
        assert ev.seeds == 2
        np.testing.assert_allclose(ev.de, (seeds[0].de + seeds[1].de) / 2)
        assert ev.metrics["MDE"] == pytest.approx(np.mean([e.metrics["MDE"] for e in seeds]))
        assert ev.metrics["MDE"] > seeds[0].metrics["MDE"]  # the noisy seed counts
    agg = rp.aggregate({"seen": evals})["seen"]
    assert agg["R"]["seeds"] == 2 and agg["R"]["folds"] == 2
    assert agg["delayed_robot"]["seeds"] == 1


def test_seed_sd_and_the_seed_rule_of_the_verdict(world: dict, tmp_path: Path) -> None:
    """R as two seeds, the second 0.2 m off: R+H+D beats R's seed mean by the session test,
    but the difference moves by more than itself from one seed to the other."""
    dst = seed_files(world, tmp_path, offset=0.2)
    evals = rp.evaluate_predictions(dst)["seen"]
    agg = rp.aggregate({"seen": evals})["seen"]
    fold_sd = [np.std([evals["R"][k].seed_metrics[s]["MDE"] for s in (0, 1)], ddof=1)
               for k in (0, 1)]
    assert agg["R"]["MDE"]["seed_sd"] == pytest.approx(np.mean(fold_sd))
    assert agg["RHD"]["MDE"]["seed_sd"] == 0.0
    res = vd.compare_methods(evals["RHD"], evals["R"])
    per_seed = []
    for s in (1, 2):
        d = [rp.evaluate_file(prediction_path(dst, "seen", "RHD", k)).de.mean(axis=1)
             - rp.evaluate_file(prediction_path(dst, "seen", "R", k, s)).de.mean(axis=1)
             for k in (0, 1)]
        per_seed.append(np.concatenate(d).mean())
    assert res["seeds"] == 2
    assert res["seed_sd_dMDE_m"] == pytest.approx(np.std(per_seed, ddof=1))
    assert res["p_sign_flip"] < rp.ALPHA and res["ci95_high"] < 0  # the test alone: better
    assert abs(res["window_dMDE_m"]) < 2 * res["seed_sd_dMDE_m"]
    assert res["verdict"] == "no clear difference"
    # with a small seed-to-seed difference the same comparison is decided
    dst = seed_files(world, tmp_path / "small", offset=0.001)
    res = vd.compare_methods(*(rp.evaluate_predictions(dst)["seen"][m] for m in ("RHD", "R")))
    assert res["verdict"] == "better" and abs(res["window_dMDE_m"]) > 2 * res["seed_sd_dMDE_m"]


def test_one_seed_of_a_trained_method_leaves_the_verdict_undecided(world: dict,
                                                                    tmp_path: Path) -> None:
    dst = seed_files(world, tmp_path, offset=None)
    evals = rp.evaluate_predictions(dst)
    res = vd.compare_methods(evals["seen"]["RHD"], evals["seen"]["R"])
    assert res["seed_sd_dMDE_m"] is None and res["p_sign_flip"] < rp.ALPHA
    assert res["verdict"] == "undecided (1 seed)"
    agg = rp.aggregate(evals)
    assert agg["seen"]["R"]["MDE"]["seed_sd"] is None
    table = rp.format_table(agg["seen"])
    assert re.search(r"\| R \|.*\| 1 \(—\) \|", table)
    assert re.search(r"\| R\+H\+D \|.*\| deterministic \|", table)
    assert "| 1 (—) | undecided (1 seed) |" in rp.ablation_markdown(vd.ablation(evals))


def test_a_seed_missing_for_one_fold_stops_the_report(world: dict, tmp_path: Path) -> None:
    dst = seed_files(world, tmp_path)
    prediction_path(dst, "seen", "R", 1, 2).unlink()
    with pytest.raises(ValueError, match=r"seen R: folds have different numbers of seed"):
        rp.evaluate_predictions(dst)


def test_seeds_that_scored_different_windows_stop_the_report(world: dict,
                                                             tmp_path: Path) -> None:
    dst = seed_files(world, tmp_path)
    r = read_predictions(prediction_path(dst, "seen", "R", 0, 2))
    keep = slice(1, None)
    write_predictions(replace(r, participant=r.participant[keep], session=r.session[keep],
                              start_t_ns=r.start_t_ns[keep], t_ns=r.t_ns[keep],
                              pred=r.pred[keep], true=r.true[keep]), dst)
    with pytest.raises(ValueError, match=r"seen R fold 0: .*score different windows"):
        rp.evaluate_predictions(dst)


def test_ratios_beside_the_paper(world: dict) -> None:
    metrics = json.loads((world["out"] / "metrics.json").read_text())
    rows = {r["quantity"]: r for r in metrics["ratios"]}
    seen = metrics["seen"]
    assert rows["R / baseline, MDE"]["ours"] == pytest.approx(
        seen["R"]["MDE"]["mean"] / seen["delayed_robot"]["MDE"]["mean"])
    assert rows["R / baseline, MDE"]["paper"] == pytest.approx(0.0434 / 0.0813)
    assert rows["FDE / MDE of R"]["paper"] == pytest.approx(0.0599 / 0.0434)
    assert rows["unseen / seen, R MDE"]["paper"] == pytest.approx(0.0498 / 0.0434)
    assert rows["R+H / R, MDE"]["ours"] is None  # R+H was not run in this world
    assert rows["unseen / seen, R MDE"]["ours"] is None  # nor the unseen protocol
    text = (world["out"] / "ratios.md").read_text()
    assert f"| R / baseline, MDE | {rows['R / baseline, MDE']['ours']:.3f} | 0.534 |" in text
    assert "| R+H / R, MDE | — | 0.975 |" in text


def test_per_participant_rows(world: dict) -> None:
    evals = rp.evaluate_predictions(world["params"].train.predictions_dir)["seen"]
    rows = participant_rows(evals)
    assert [r["fold"] for r in rows] == [0, 1]
    for r in rows:
        ev = evals["R"][r["fold"]]
        assert r["participant"] == "p01+p02" and r["windows"] == ev.windows
        assert r["R_MDE"] == ev.metrics["MDE"]
        assert r["RHD_FDE"] == evals["RHD"][r["fold"]].metrics["FDE"]
        assert r["best_variant"] == "RHD"  # the world's least noisy variant
    text = participants_markdown(rows, rp.labels())
    assert "| p01+p02 |" in text and "R+H+D" in text
    assert (world["out"] / "unseen_participants.md").read_text().count("no `unseen`") == 1


def test_pairing_matches_windows_by_key_not_by_row(world: dict, tmp_path: Path) -> None:
    src = Path(world["params"].train.predictions_dir)
    dst = tmp_path / "pred"
    shutil.copytree(src, dst)
    r1 = read_predictions(prediction_path(dst, "seen", "R", 1))
    perm = np.random.default_rng(5).permutation(len(r1.start_t_ns))[:-3]  # shuffle, drop 3
    write_predictions(replace(r1, participant=r1.participant[perm], session=r1.session[perm],
                              start_t_ns=r1.start_t_ns[perm], t_ns=r1.t_ns[perm],
                              pred=r1.pred[perm], true=r1.true[perm]), dst)
    evals = rp.evaluate_predictions(dst)["seen"]
    res = vd.compare_methods(evals["RHD"], evals["R"])
    assert res["windows"] == len(world["wa"]) - 3 and res["unmatched"] == 3
    # on the matched windows the per-fold difference is the plain difference of MDEs
    rhd1 = world["written"][("RHD", 1)]
    kept = set(zip(r1.participant[perm], r1.session[perm], r1.start_t_ns[perm], strict=True))
    keep = np.array([k in kept for k in zip(rhd1.participant, rhd1.session, rhd1.start_t_ns,
                                            strict=True)])
    d1 = (displacement_errors(rhd1.pred[keep], rhd1.true[keep]).mean()
          - displacement_errors(r1.pred[perm], r1.true[perm]).mean())
    d0 = (summarize(world["written"][("RHD", 0)].pred, world["written"][("RHD", 0)].true)["MDE"]
          - summarize(world["written"][("R", 0)].pred, world["written"][("R", 0)].true)["MDE"])
    assert res["dMDE"]["mean"] == pytest.approx((d0 + d1) / 2)


def test_bad_prediction_folders_fail_clearly(world: dict, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no prediction files"):
        rp.evaluate_predictions(tmp_path / "nothing")
    src = prediction_path(world["params"].train.predictions_dir, "seen", "R", 0)
    wrong = tmp_path / "pred" / "seen" / "RH" / "fold-0.parquet"
    wrong.parent.mkdir(parents=True)
    shutil.copy(src, wrong)
    with pytest.raises(ValueError, match="disagrees with its path"):
        rp.evaluate_predictions(tmp_path / "pred")


def test_report_without_shards_skips_trajectories(world: dict, tmp_path: Path) -> None:
    s = report_stage.run_report(world["params"], tmp_path / "rep", track=False,
                      windows_dir=tmp_path / "no-windows")
    assert s["trajectories"] == {} and "trajectories_seen.png" in s["skipped"][0]
    assert (tmp_path / "rep" / "plots" / "horizon_seen.png").is_file()
    assert json.loads((tmp_path / "rep" / "metrics.json").read_text()) == \
        world["summary"]["metrics"]


def test_mlflow_report_run(world: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/m.db")
    monkeypatch.chdir(tmp_path)  # artifacts land in tmp_path/mlruns
    from mlflow.tracking import MlflowClient

    from hapticguide.pipeline import tracking
    tracking.setup()
    client = MlflowClient()
    ours = world["summary"]["metrics"]["seen"]
    params = world["params"]
    good = tracking.parent_run("gru", "seen", "R",  # display name "R"
                               tracking.identity(train_stage("seen", "R"), params))
    stale = tracking.parent_run("baseline", "seen", "delayed_robot",
                                tracking.identity("baselines@seen", params))
    for run_id, method, shift in ((good, "R", 0.0), (stale, "delayed_robot", 0.01)):
        for m in METRIC_NAMES:
            client.log_metric(run_id, f"test_{m}_mean", ours[method][m]["mean"] + shift)

    s = report_stage.run_report(world["params"], tmp_path / "rep", trajectories=False)
    assert s["parents"] == {"seen/R": {"run_id": good, "agrees": True},
                            "seen/delayed_robot": {"run_id": stale, "agrees": False}}
    run = client.get_run(s["run_id"])
    assert run.data.tags["role"] == "report" and run.data.tags["stage"] == "report"
    assert run.data.tags["git_commit"]
    assert run.data.metrics["seen/RHD_vs_R/window_dMDE_m"] < 0
    assert not any(k.startswith("test_") for k in run.data.metrics)  # parents hold those
    parent = client.get_run(good).data  # the ablation is on the parents too
    abl = world["summary"]["metrics"]["ablation"]["seen"]["R_vs_delayed_robot"]
    assert parent.tags["verdict_vs_delayed_robot"] == abl["verdict"]
    assert parent.metrics["dMDE_vs_delayed_robot"] == pytest.approx(abl["window_dMDE_m"])
    assert parent.metrics["test_MDE_seed_sd"] == 0.0
    assert run.data.metrics["parents_disagreeing"] == 1
    names = {a.path for a in client.list_artifacts(s["run_id"], "report")}
    assert {"report/metrics.json", "report/table1.md", "report/ablation.md"} <= names
    plots = {a.path for a in client.list_artifacts(s["run_id"], "report/plots")}
    assert "report/plots/horizon_seen.png" in plots


def test_informed_modalities_are_checked_against_twice_the_seed_sd() -> None:
    """Only where the probe finds a modality informative; 'no' when the GRU with it is
    worse by more than twice the seed SD, 'yes' within it, undecided with one seed."""
    def row(d: float, verdict: str, sd: float | None) -> dict:
        return {"window_dMDE_m": d, "verdict": verdict, "seed_sd_dMDE_m": sd}

    rows = {"RH_vs_R": row(-0.002, "better", 0.0003),
            "ridge_RH_vs_ridge_R": row(-0.002, "better", 0.0),
            "RD_vs_R": row(0.0009, "worse", 0.0003),  # 0.9 mm > 2 x 0.3 mm
            "ridge_RD_vs_ridge_R": row(-0.0017, "better", 0.0),
            "RHD_vs_RH": row(0.0005, "worse", 0.0003),  # 0.5 mm <= 0.6 mm
            "ridge_RHD_vs_ridge_RH": row(-0.0012, "better", 0.0)}
    text = "\n".join(rp.informed_modalities_markdown(rows))
    assert "| H | -2.0 | -2.0 (better) | 0.6 | yes |" in text
    assert "| D | -1.7 | +0.9 (worse) | 0.6 | **no** |" in text
    assert "| D given H | -1.2 | +0.5 (worse) | 0.6 | yes |" in text
    rows["ridge_RD_vs_ridge_R"] = row(-0.0001, "no clear difference", 0.0)
    assert "| D |" not in "\n".join(rp.informed_modalities_markdown(rows))  # no information
    rows["RH_vs_R"] = row(0.001, "undecided (1 seed)", None)
    assert "| H | -2.0 | +1.0 (undecided (1 seed)) | — | not measured (1 seed) |" in \
        "\n".join(rp.informed_modalities_markdown(rows))


def test_a_registered_modality_gets_its_rows_without_edits(world: dict, tmp_path: Path) -> None:
    """A toy vector modality X: its variants join the tables, the ablation (R+X vs R), the
    horizon columns, the ratios and the probes, with a fallback colour; the paper's
    variants keep their rows, colours and order."""
    paper_colors = rp.colors()
    dst = tmp_path / "pred"
    shutil.copytree(Path(world["params"].train.predictions_dir), dst)
    toy = registry.Modality(letter="X", key="imu", label="imu",
                            message_types={"sensor_msgs/msg/Imu": (0, 1)}, features=("a_x",))
    with registry.registered(toy):
        for k in (0, 1):
            r = read_predictions(prediction_path(dst, "seen", "R", k))
            write_predictions(replace(r, method="RX", pred=r.pred * 0.999 + r.true * 0.001),
                              dst)
        assert rp.variants() == ("R", "RH", "RD", "RHD", "RX", "RHX", "RDX", "RHDX")
        assert rp.method_order()[:9] == ("delayed_robot", *rp.variants())
        assert rp.label("RX") == "R+X" and rp.label("ridge_RX") == "Ridge (R+X inputs)"
        assert ("RX", "R") in rp.comparisons() and ("ridge_RX", "ridge_R") in rp.comparisons()
        colors = rp.colors()
        assert {m: colors[m] for m in paper_colors} == paper_colors
        assert colors["RX"] in rp.FALLBACK_COLORS and colors["ridge_RX"] == colors["RX"]
        assert len({colors[v] for v in rp.variants()}) == len(rp.variants())
        params = world["params"].model_copy(update={
            "train": world["params"].train.model_copy(update={"predictions_dir": str(dst)})})
        s = report_stage.run_report(params, tmp_path / "rep", track=False, trajectories=False)
        from hapticguide.sim.calibration import probe_variants
        assert probe_variants()["RHDX"] == "+ H + D + X"
    out = tmp_path / "rep"
    assert "RX_vs_R" in s["metrics"]["ablation"]["seen"]
    assert "| R+X vs R | 2 |" in (out / "ablation.md").read_text()
    assert "| R+X | " in (out / "table1.md").read_text()
    assert "R+X" in pd.read_csv(out / "plots" / "horizon_seen_DE_m.csv").columns
    assert "R+X / R, MDE" in {r["quantity"] for r in s["metrics"]["ratios"]}
    # the paper's variants' lines are those of the report without X
    before = (world["out"] / "ablation.md").read_text().splitlines()
    after = (out / "ablation.md").read_text().splitlines()
    assert [line for line in after if "R+X" not in line] == before
    assert rp.variants() == ("R", "RH", "RD", "RHD")  # X is gone after the block
