"""PNG figures for people to read: learning curves (paper Fig. 4) and trajectories (Fig. 5).

matplotlib is an optional dependency (`pip install 'bento-lfd[plots]'`) and is imported only
here, on the non-interactive Agg backend.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from policy.evaluation import Evaluation

JOINT_TITLES = {"wrist_flex": "Wrist flexion/extension", "wrist_rot": "Wrist rotation",
                "hand": "Hand open/close", "shoulder": "Shoulder rotation", "elbow": "Elbow"}
COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple")


class PlotUnavailable(RuntimeError):
    pass


def _pyplot():  # type: ignore[no-untyped-def]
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
    plt = _pyplot()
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
                        title: str = "") -> None:
    """Median and quartiles of |error| per window over training, per joint (Fig. 4 style).

    `curve` is (windows, joints, 4) = mean, q1, median, q3 (as `policy.training.window_stats`).
    """
    plt = _pyplot()
    n = len(joints)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 3.6), sharey=True, squeeze=False)
    minutes = (np.arange(curve.shape[0]) + 1) * window_s / 60.0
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
