"""Matplotlib figures: the paper's Fig. 3a, 3b, 4a, runtimes, and per-frame views of the pipeline."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # figures are written to files; no screen is assumed
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxskel import evaluate  # noqa: E402
from jaxskel.skeleton import BONES, JOINTS, LABELLED_JOINTS  # noqa: E402

PAPER_MEDIAN_BOUND_MM = 80.0  # Fig. 3a: every joint's median below 80 mm
_LABEL_COLORS = {
    "Head": "tab:red",
    "HandL": "tab:blue",
    "HandR": "tab:cyan",
    "FootL": "tab:green",
    "FootR": "tab:olive",
    "Neck": "tab:purple",
    "Pelvis": "tab:brown",
}


def _save(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def fig3a_boxplots(errors_mm: np.ndarray, ok: np.ndarray, path: Path) -> Path:
    """Per-joint error box plots (whiskers at the 5th/95th percentiles), as the paper's Fig. 3a."""
    good = np.asarray(errors_mm)[np.asarray(ok, bool)]
    fig, ax = plt.subplots(figsize=(10, 4))
    ax.boxplot([good[:, j] for j in range(len(JOINTS))], whis=(5, 95), showfliers=False)
    ax.set_xticks(range(1, len(JOINTS) + 1), JOINTS, rotation=45, ha="right")
    ax.axhline(PAPER_MEDIAN_BOUND_MM, color="tab:red", ls="--", lw=1, label="paper: medians below 80 mm")
    ax.set_ylabel("distance to ground truth [mm]")
    ax.set_title(f"Joint errors over {len(good)} frames")
    ax.legend(loc="upper right")
    return _save(fig, path)


def fig3b_within_curve(errors_mm: np.ndarray, ok: np.ndarray, path: Path) -> Path:
    """The paper's Fig. 3b: the share of joint estimates within a threshold (what the paper plots,
    :func:`jaxskel.evaluate.joints_within_curve`), with the paper's two points, and the stricter
    share of frames with all joints within it."""
    thresholds = evaluate.CURVE_THRESHOLDS_MM
    joints = evaluate.joints_within_curve(errors_mm, ok, thresholds)
    frames = evaluate.all_joints_within_curve(errors_mm, ok, thresholds)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(thresholds, 100 * joints, label="jaxskel: joints within")
    ax.plot(thresholds, 100 * frames, ls="--", label="jaxskel: frames with all joints within")
    ax.plot([50, 100], [50, 95], "o", color="tab:red", label="paper: >50 % at 50 mm, >95 % at 100 mm")
    ax.set_xlabel("threshold [mm]")
    ax.set_ylabel("within the threshold [%]")
    ax.set_ylim(0, 101)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    return _save(fig, path)


def fig4a_hand_over_time(
    frames: np.ndarray, errors_mm: np.ndarray, path: Path, joint: str = "HandL", sequence: str = ""
) -> Path:
    """A joint's error over time (paper's Fig. 4a: the left hand on 13_18)."""
    fig, ax = plt.subplots(figsize=(9, 3))
    ax.plot(frames, errors_mm, lw=0.8)
    ax.axhline(evaluate.LIMB_ERROR_MM, color="tab:red", ls="--", lw=1, label="100 mm")
    ax.set_xlabel("frame")
    ax.set_ylabel(f"{joint} error [mm]")
    ax.set_title(f"{joint} error over time {sequence}".strip())
    ax.legend(loc="upper right")
    return _save(fig, path)


def runtime_bars(timing_ms: dict, path: Path, paper_ms: dict | None = None) -> Path:
    """Median milliseconds per stage, ours beside the paper's where it gives one."""
    stages = [s for s in timing_ms if s != "total"]
    ours = [timing_ms[s] for s in stages]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    x = np.arange(len(stages))
    ax.bar(x - 0.2, ours, 0.4, label="jaxskel (this machine)")
    if paper_ms:
        ax.bar(x + 0.2, [paper_ms.get(s, np.nan) for s in stages], 0.4, label="paper (GTX 280 + i7)")
    ax.set_xticks(x, stages)
    ax.set_ylabel("ms per frame (median)")
    ax.legend()
    return _save(fig, path)


def _set_equal_3d(ax, points):
    points = np.asarray(points).reshape(-1, 3)
    center = (points.max(0) + points.min(0)) / 2
    half = (points.max(0) - points.min(0)).max() / 2 + 0.05
    ax.set_xlim(center[0] - half, center[0] + half)
    ax.set_ylim(center[1] - half, center[1] + half)
    ax.set_zlim(center[2] - half, center[2] + half)


def draw_skeleton(ax, joints, color="k", label=None, lw=2.0):
    joints = np.asarray(joints)
    for k, (p, c) in enumerate(BONES):
        ax.plot(*joints[[p, c]].T, color=color, lw=lw, label=label if k == 0 else None)


def frame_figure(
    path: Path,
    silhouettes=None,
    occupied_points=None,
    graph=None,
    labels=None,
    joints=None,
    truth=None,
    title: str = "",
    n_views: int = 3,
) -> Path:
    """One frame: silhouettes of a few cameras, then a 3D view of hull, graph, labels and skeletons.

    ``occupied_points`` (V, 3) world positions of occupied voxels; ``graph`` a ``SkeletalGraph``;
    ``labels`` a mapping joint name -> graph node index; ``joints``/``truth`` (15, 3).
    """
    views = [] if silhouettes is None else list(range(min(n_views, len(silhouettes))))
    fig = plt.figure(figsize=(4 * (len(views) + 1.5), 4.5))
    for k, cam in enumerate(views):
        ax = fig.add_subplot(1, len(views) + 1, k + 1)
        ax.imshow(silhouettes[cam], cmap="gray")
        ax.set_title(f"camera {cam}")
        ax.axis("off")
    ax = fig.add_subplot(1, len(views) + 1, len(views) + 1, projection="3d")
    everything = []
    if occupied_points is not None and len(occupied_points):
        pts = np.asarray(occupied_points)
        sample = pts[:: max(1, len(pts) // 4000)]
        ax.scatter(*sample.T, s=1, c="0.75", alpha=0.3)
        everything.append(pts)
    if graph is not None:
        pos = np.asarray(graph.positions)
        for i, p in enumerate(np.asarray(graph.parent)):
            if p >= 0:
                ax.plot(*pos[[i, p]].T, color="tab:orange", lw=1.5)
        everything.append(pos)
        if labels:
            for name in LABELLED_JOINTS:
                node = labels.get(name)
                if node is not None and node >= 0:
                    ax.scatter(*pos[node], s=40, color=_LABEL_COLORS[name], label=name, depthshade=False)
    if truth is not None:
        draw_skeleton(ax, truth, color="0.2", label="ground truth", lw=1.0)
        everything.append(np.asarray(truth))
    if joints is not None:
        draw_skeleton(ax, joints, color="tab:red", label="estimate")
        everything.append(np.asarray(joints))
    if everything:
        _set_equal_3d(ax, np.concatenate([np.asarray(e).reshape(-1, 3) for e in everything]))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.legend(loc="upper left", fontsize=7)
    fig.suptitle(title)
    return _save(fig, path)
