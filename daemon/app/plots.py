"""PNG figures for people to read: learning curves (paper Fig. 4) and trajectories (Fig. 5).

matplotlib is an optional dependency (`pip install 'bento-lfd[plots]'`) and is imported only
here, on the non-interactive Agg backend.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from policy.evaluation import Evaluation

JOINT_TITLES = {"wrist_flex": "Wrist flexion/extension", "wrist_rot": "Wrist rotation",
                "hand": "Hand open/close", "shoulder": "Shoulder rotation", "elbow": "Elbow"}
COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple")


class PlotUnavailable(RuntimeError):
    pass


def pyplot():  # type: ignore[no-untyped-def]
    """matplotlib.pyplot on the file-only Agg backend, or PlotUnavailable."""
    try:
        import matplotlib
    except ImportError:
        raise PlotUnavailable("plots need matplotlib: pip install 'bento-lfd[plots]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _title(joint: str) -> str:
    return JOINT_TITLES.get(joint, joint)


def plot_trajectories(ev: Evaluation, path: str | Path, title: str = "") -> None:
    """Target and achieved angle per joint: learned (greedy) policy beside the reactive baseline."""
    plt = pyplot()
    n = len(ev.joints)
    fig, axes = plt.subplots(n, 1, figsize=(10, 2.6 * n + 0.6), sharex=True, squeeze=False)
    summary = ev.summary()
    for k, (ax, joint) in enumerate(zip(axes[:, 0], ev.joints, strict=True)):
        s = summary[joint]
        ax.plot(ev.t, ev.targets[:, k], color="0.6", lw=2.5, label="target (demonstrated)")
        ax.plot(ev.t, ev.greedy[:, k], color=COLOURS[k % len(COLOURS)], lw=1.3,
                label=f"learned policy, mean action (MAE {s.acrl_greedy_mae:.3f} rad)")
        ax.plot(ev.t, ev.reactive[:, k], color="k", lw=0.8, ls="--",
                label=f"reactive baseline (MAE {s.reactive_mae:.3f} rad)")
        ax.set_ylabel("angle (rad)")
        ax.set_title(_title(joint), loc="left", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8, framealpha=0.85)
    axes[-1, 0].set_xlabel("time (s)")
    fig.suptitle(title or "Target and achieved joint angles on a held-out demonstration")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_learning_curve(curve: np.ndarray, window_s: float, joints: Sequence[str],
                        path: str | Path, reactive: Sequence[float] | None = None,
                        title: str = "", total_s: float | None = None) -> None:
    """Median and quartiles of |error| per window over training, per joint (Fig. 4 style).

    `curve` is (windows, joints, 4) = mean, q1, median, q3 (as `policy.training.window_stats`).
    """
    plt = pyplot()
    n = len(joints)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 3.6), sharey=True, squeeze=False)
    ends = (np.arange(curve.shape[0]) + 1) * window_s
    if total_s is not None:  # a trailing partial window ends with the training
        ends = np.minimum(ends, total_s)
    minutes = ends / 60.0
    for k, (ax, joint) in enumerate(zip(axes[0], joints, strict=True)):
        c = COLOURS[k % len(COLOURS)]
        ax.fill_between(minutes, curve[:, k, 1], curve[:, k, 3], color=c, alpha=0.25,
                        label="interquartile range")
        ax.plot(minutes, curve[:, k, 2], color=c, marker="o", ms=3, label="median")
        if reactive is not None:
            ax.axhline(reactive[k], color="k", ls="--", lw=1, label="reactive baseline")
        ax.set_yscale("log")
        ax.set_title(_title(joint), fontsize=10)
        ax.set_xlabel("experience (min)")
        ax.grid(alpha=0.3, which="both")
    axes[0, 0].set_ylabel(f"|target − angle| per {window_s / 60:g}-min window (rad)")
    axes[0, -1].legend(fontsize=8)
    fig.suptitle(title or "Learning curve")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_demo_trajectories(demo: Any, training: Any, test: Any, joints: Sequence[str],
                           tick_s: float, window_s: float, path: str | Path,
                           span_s: float = 40.0) -> None:
    """Fig. 5 style: target and achieved angle early in training, late in training, and when
    deployed on a fresh performance."""
    plt = pyplot()
    traj = training.trajectory
    n_rows = len(demo.t)
    ticks = traj.positions.shape[0]
    span = round(span_s / tick_s)
    early = np.arange(0, min(span, ticks))
    late = np.arange(max(0, ticks - span), ticks)
    test_n = len(test.t) - 1
    shown = np.arange(0, min(span, test_n))
    columns = [("early in training", early), ("late in training", late),
               ("deployed", shown)]
    fig, axes = plt.subplots(len(joints), 3, figsize=(14, 2.5 * len(joints) + 0.8),
                             squeeze=False, sharey="row")
    for k, joint in enumerate(joints):
        target_col = np.asarray(demo.targets[joint])
        for c, (label, idx) in enumerate(columns):
            ax = axes[k, c]
            if c < 2:
                t = (idx + 1) * tick_s
                tgt = target_col[(idx + 1) % n_rows]
                got = traj.positions[idx, k]
                ax.set_xlabel("experience (s)" if k == len(joints) - 1 else "")
            else:
                t = test.t[idx + 1] - test.t[0]
                tgt = np.asarray(test.targets[joint])[idx + 1]
                got = np.asarray(test.measured[joint])[idx + 1]
                ax.set_xlabel("time (s)" if k == len(joints) - 1 else "")
            ax.plot(t, tgt, color="0.6", lw=2.5, label="target (demonstrated)")
            ax.plot(t, got, color=COLOURS[k % len(COLOURS)], lw=1.2, label="learned policy")
            mae = float(np.mean(np.abs(tgt - got)))
            ax.set_title(f"{_title(joint)}: {label} (MAE {mae:.3f} rad)", fontsize=9,
                         loc="left")
            ax.grid(alpha=0.3)
            if c == 0:
                ax.set_ylabel("angle (rad)")
        axes[k, 0].legend(loc="upper right", fontsize=7)
    fig.suptitle("Target and achieved joint angles: training (left, middle) and deployment")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
