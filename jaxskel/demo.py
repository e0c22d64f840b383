"""``jaxskel demo``: the whole pipeline on the built-in walk, no download needed.

Renders the procedural walk from a 10-camera ring, carves, scoops, labels and fits every 8th frame,
scores the estimate against the walk's own joints, and writes ``metrics.json`` (the evaluation
format), ``frames/builtin.csv`` and figures: one frame's silhouettes beside its carved hull, the
skeletal graph with the labelled nodes, and the estimated and true skeletons; Fig. 3a/3b-style
error plots.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from jaxskel import batch, evaluate, viz
from jaxskel.config import DataConfig, ExperimentConfig, RigConfig, dump_config
from jaxskel.skeleton import JOINTS, LABELLED_JOINTS

DEMO_FRAME_STEP = 8


def demo_config(n_cameras: int = 10) -> ExperimentConfig:
    return ExperimentConfig(name="demo", data=DataConfig(source="builtin", frame_step=DEMO_FRAME_STEP),
                            rig=RigConfig(n_cameras=n_cameras), workers=1)


def run_demo(out_dir: Path = Path("out/demo"), n_cameras: int = 10) -> dict:
    out_dir = Path(out_dir)
    for stale in ("chunks", "frames"):  # the demo always runs afresh
        shutil.rmtree(out_dir / stale, ignore_errors=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    config = demo_config(n_cameras)
    dump_config(config, out_dir / "config.yaml")
    per_sequence = batch.run_batch(config, out_dir, workers=1, progress=True)
    metrics = evaluate.build_metrics(per_sequence, batch.median_timing(per_sequence))
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    seq = per_sequence["builtin"]
    figures = out_dir / "figures"
    if seq["ok"].any():
        viz.fig3a_boxplots(seq["errors_mm"], seq["ok"], figures / "joint_errors.png")
    viz.fig3b_within_curve(seq["errors_mm"], seq["ok"], figures / "joints_within.png")
    frame_path = _frame_figure(config, figures / "frame.png")
    total = metrics["total"]
    print(f"\njaxskel demo: built-in walk, {total['frames']} frames, {n_cameras} cameras, "
          f"{total['failed']} failed; statuses {total.get('status_counts', {})}")
    print("per-joint error [mm]     median    p95")
    for joint in JOINTS:
        stats = total["joint_error_mm"][joint]
        if stats["median"] is not None:
            print(f"  {joint:<10}           {stats['median']:7.1f} {stats['p95']:7.1f}")
    print(f"joints within 50 / 100 mm: {total['joints_within']['50']:.1%} / {total['joints_within']['100']:.1%}; "
          f"frames with all joints within: {total['all_joints_within']['50']:.1%} / {total['all_joints_within']['100']:.1%}")
    print("median ms per frame: " + ", ".join(f"{k} {v:.1f}" for k, v in metrics["timing_ms"].items()))
    print(f"wrote {out_dir / 'metrics.json'}, {frame_path} and {figures}")
    return metrics


def _frame_figure(config: ExperimentConfig, path: Path) -> Path:
    """Silhouettes, hull, graph with labels, estimate and ground truth of the walk's middle frame."""
    from jaxskel import render, skeleton

    estimator, rig, positions, names = batch._estimator(config, "builtin")
    frame = positions.shape[0] // 2
    silhouettes = render.render_silhouettes(rig, positions[frame], names)
    result = estimator(silhouettes)
    occupied = None
    if result.occupancy is not None and result.grid is not None:
        occupied = result.grid.index_to_world(np.argwhere(result.occupancy))
    labels = None if result.labels is None else {j: result.labels.node(j) for j in LABELLED_JOINTS}
    truth = skeleton.cmu_joints(positions[frame], names)
    return viz.frame_figure(path, silhouettes=silhouettes, occupied_points=occupied, graph=result.graph, labels=labels,
                            joints=result.joints, truth=truth, title=f"built-in walk, frame {frame + 1}: {result.status}")
