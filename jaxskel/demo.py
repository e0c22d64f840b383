"""``jaxskel demo``: the whole pipeline on the built-in walk, no download needed.

The demo is ``jaxskel run configs/demo.yaml`` run from the package: :data:`DEMO_YAML` holds that
config's values (a test checks that both load to the same config), and the same runner
(:func:`jaxskel.experiment.run_evaluation`) renders the procedural walk from a 10-camera ring,
carves, scoops, labels and fits every 4th frame, scores the estimates against the walk's own joints
and writes ``metrics.json``, ``frames/builtin.csv``, Table 1 and the same figures under the same
names (``figures/fig3a_joint_errors.png``, ``fig3b_joints_within.png``, ``fig4a_handL_builtin.png``,
``runtime.png``). The demo adds ``figures/frame.png``: the walk's middle frame, its silhouettes beside
its carved hull, the skeletal graph with the labelled nodes, and the estimated and true skeletons.
It always starts afresh (earlier results in its folder are replaced).
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np

from jaxskel import batch, viz
from jaxskel.config import ExperimentConfig, load_config
from jaxskel.skeleton import LABELLED_JOINTS

# The values of configs/demo.yaml (tests/test_demo.py checks that the two load to the same config).
DEMO_YAML = """\
name: demo
experiment: evaluate
data:
  source: builtin
  builtin_seconds: 4.0
  frame_step: 4
rig:
  n_cameras: 10
grid:
  shape: [96, 96, 128]
  voxel_size: 0.015
"""


def demo_config(n_cameras: int = 10) -> ExperimentConfig:
    """configs/demo.yaml's config, with a ring of ``n_cameras`` cameras."""
    overrides = [] if n_cameras == 10 else [f"rig.n_cameras={n_cameras}"]
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "demo.yaml"
        path.write_text(DEMO_YAML)
        return load_config(path, overrides)


def run_demo(out_dir: Path = Path("out/demo"), n_cameras: int = 10, progress: bool = True) -> dict:
    from jaxskel import experiment

    out_dir = Path(out_dir)
    for stale in ("chunks", "frames", "figures"):
        shutil.rmtree(out_dir / stale, ignore_errors=True)
    (out_dir / "config.yaml").unlink(missing_ok=True)
    config = demo_config(n_cameras)
    metrics = experiment.run_evaluation(config, out_dir, workers=1, progress=progress)
    frame_path = _frame_figure(config, out_dir / "figures" / "frame.png")
    if progress:
        print(
            f"jaxskel demo: built-in walk, {n_cameras} cameras; wrote {out_dir / 'metrics.json'}, {frame_path} "
            f"and the figures in {out_dir / 'figures'}"
        )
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
    return viz.frame_figure(
        path,
        silhouettes=silhouettes,
        occupied_points=occupied,
        graph=result.graph,
        labels=labels,
        joints=result.joints,
        truth=truth,
        title=f"built-in walk, frame {frame + 1}: {result.status}",
    )
