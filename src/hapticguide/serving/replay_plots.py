"""Pictures of a replay (:mod:`hapticguide.serving.replay`) for people without Foxglove.

* PNG: the session from above (robot and person paths, every ``every``-th prediction next to
  what the person then did; for a Gaussian-head model the 90 % ellipses 1, 2 and 3 s ahead,
  the ones the MCAP carries) and the mean displacement error per horizon over the replay;
* MP4: one frame per tick (played at the recording's 4 Hz): paths so far, the observed
  ticks, the 3 s prediction and the recorded future.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from hapticguide.evaluation.metrics import horizon_errors
from hapticguide.evaluation.uncertainty import ellipse_outline
from hapticguide.serving.ticks import Tick

ROBOT, PERSON, OBSERVED, PREDICTED, ACTUAL = "0.55", "black", "tab:blue", "tab:red", "tab:green"
ELLIPSE_SECONDS = (1, 2, 3)  #: horizons whose 90 % ellipses the PNG draws
# the same colours in BGR for OpenCV
_BGR = {"robot": (140, 140, 140), "person": (40, 40, 40), "observed": (180, 119, 31),
        "predicted": (40, 39, 214), "actual": (44, 160, 44)}


def plot_replay(ticks: list[Tick], records: list[dict], tick_s: float, path: Path,
                title: str, ellipse_level: float, every: int = 8) -> None:
    """The PNG described in the module docstring (``ellipse_level``: the region a
    Gaussian-head model's ellipses show, the MCAP's)."""
    from matplotlib.figure import Figure  # no pyplot: no global backend state

    fig = Figure(figsize=(11, 5), layout="constrained")
    ax, ax_h = fig.subplots(1, 2, width_ratios=(1.6, 1))
    robot = np.stack([t.robot for t in ticks])
    human = np.stack([t.human for t in ticks])
    ax.plot(robot[:, 0], robot[:, 1], color=ROBOT, lw=1, label="robot")
    ax.plot(human[:, 0], human[:, 1], color=PERSON, lw=1, label="person")
    ax.plot(*robot[0, :2], "s", color=ROBOT, ms=6, label="robot at start")
    for j, rec in enumerate(records[::every]):
        p = rec["prediction"]
        ax.plot(p.world[:, 0], p.world[:, 1], color=PREDICTED, lw=1.5,
                label="predicted 3 s" if j == 0 else None)
        ax.plot(rec["true"][:, 0], rec["true"][:, 1], color=ACTUAL, lw=1.2, ls=":",
                label="recorded 3 s" if j == 0 else None)
        ax.plot(*rec["observed"][-1, :2], "o", color=OBSERVED, ms=3,
                label="last observed tick" if j == 0 else None)
        if p.cov is not None:
            steps = [round(s / tick_s) - 1 for s in ELLIPSE_SECONDS]
            for k, ring in zip(steps, ellipse_outline(p.world[steps, :2], p.cov[steps],
                                                           ellipse_level),
                               strict=True):
                ax.plot(ring[:, 0], ring[:, 1], color=PREDICTED, lw=0.8, alpha=0.5,
                        label=(f"predicted {100 * ellipse_level:g} % region, 1 / 2 / 3 s"
                               if j == 0 and k == steps[0] else None))
    ax.set_aspect("equal", adjustable="datalim")
    ax.set(xlabel="x [m] (world)", ylabel="y [m]",
           title=f"{title}: every {every * tick_s:g} s of predictions")
    ax.legend(loc="best", fontsize=8)
    if records:
        pred = np.stack([r["prediction"].world for r in records])
        true = np.stack([r["true"] for r in records])
        de = horizon_errors(pred, true)["DE_m"]
        horizon = tick_s * np.arange(1, de.size + 1)
        ax_h.plot(horizon, de, "o-", color=PREDICTED)
    ax_h.set(xlabel="horizon [s]", ylabel="mean displacement error [m]",
             title=f"{len(records)} predictions")
    ax_h.grid(alpha=0.3)
    fig.savefig(path, dpi=110)


def write_video(ticks: list[Tick], records: list[dict], tick_hz: float, path: Path,
                size: tuple[int, int] = (640, 480)) -> int:
    """The MP4 described in the module docstring; returns the number of frames."""
    w, h = size
    robot = np.stack([t.robot for t in ticks])
    human = np.stack([t.human for t in ticks])
    pts = np.concatenate([robot[:, :2], human[:, :2]])
    lo, hi = pts.min(axis=0) - 0.5, pts.max(axis=0) + 0.5
    scale = min((w - 20) / (hi[0] - lo[0]), (h - 50) / (hi[1] - lo[1]))

    def px(xy: np.ndarray) -> np.ndarray:
        """World (..., 2) -> pixel (..., 2) int32, y up."""
        u = 10 + (xy[..., 0] - lo[0]) * scale
        v = h - 10 - (xy[..., 1] - lo[1]) * scale
        return np.stack([u, v], -1).round().astype(np.int32)

    by_index = {r["index"]: r for r in records}
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), tick_hz, (w, h))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV cannot write MP4 video to {path}")
    try:
        for i, tick in enumerate(ticks):
            img = np.full((h, w, 3), 255, np.uint8)
            cv2.polylines(img, [px(robot[: i + 1, :2])], False, _BGR["robot"], 1, cv2.LINE_AA)
            cv2.polylines(img, [px(human[: i + 1, :2])], False, _BGR["person"], 1, cv2.LINE_AA)
            rec = by_index.get(i)
            if rec is not None:
                for key, xy in (("observed", rec["observed"]), ("actual", rec["true"]),
                                ("predicted", rec["prediction"].world)):
                    cv2.polylines(img, [px(xy[:, :2])], False, _BGR[key], 2, cv2.LINE_AA)
            c = px(tick.robot[:2])
            tip = px(tick.robot[:2] + 0.3 * np.array([np.cos(tick.robot[2]),
                                                      np.sin(tick.robot[2])]))
            cv2.arrowedLine(img, tuple(c.tolist()), tuple(tip.tolist()), _BGR["robot"], 2)
            label = f"t = {(tick.t_ns - ticks[0].t_ns) / 1e9:6.2f} s"
            label += "   red: predicted 3 s, green: recorded, blue: observed" if rec else \
                "   (no prediction at this tick)"
            cv2.putText(img, label, (10, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1,
                        cv2.LINE_AA)
            writer.write(img)
    finally:
        writer.release()
    return len(ticks)
