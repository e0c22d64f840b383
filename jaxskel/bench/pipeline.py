"""Speed of the whole estimator on frames of a real CMU sequence at the paper's settings.

10 cameras at 640 x 480, the 96 x 96 x 128 grid of 15 mm, frames of 13_29 (jumping jacks, twists,
squats) rendered once up front. A first pass over all frames compiles every padded graph size they
need; then each frame is timed end to end (carve -> scoop -> prune -> match -> fit), single
stream, one frame at a time.
Reports the median total and the median of each stage. Falls back to the built-in walk, and says so,
when the CMU data are not there.

    jaxskel bench --stages pipeline    (or python -m jaxskel.bench.pipeline [--quick] [--out FILE])
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import jax
import numpy as np

from jaxskel import batch, datasets, pipeline, render, skeleton
from jaxskel.config import DataConfig, ExperimentConfig

SEQUENCE = "13_29"


def frames_of(sequence: str = SEQUENCE, n_frames: int = 40):
    """(rig, template, silhouettes list, data label) for ``n_frames`` frames spread over the sequence."""
    cmu = datasets.cmu_dir(required=False)
    if cmu is not None and (cmu / sequence.split("_")[0]).is_dir():
        config = ExperimentConfig(data=DataConfig(source="cmu", cmu_dir=str(cmu), sequences=(sequence,)))
        label = f"CMU {sequence}"
    else:
        config = ExperimentConfig(data=DataConfig(source="builtin"))
        sequence, label = "builtin", "built-in walk (CMU data not found)"
    skel, positions, names = batch.load_sequence(
        config.data.source, sequence, config.data.cmu_dir, config.data.builtin_seconds
    )
    rig = batch.sequence_rig(config, positions)
    picks = np.linspace(0, positions.shape[0] - 1, n_frames).astype(int)
    silhouettes = [render.render_silhouettes(rig, positions[f], names) for f in picks]
    return rig, skeleton.template_from_asf(skel), silhouettes, label


def run(quick: bool = False) -> dict:
    rig, template, silhouettes, label = frames_of(n_frames=15 if quick else 40)
    estimator = pipeline.PoseEstimator(rig, template)
    for frame in silhouettes:  # compile (once per padded graph size the frames need)
        estimator(frame)
    stages: dict[str, list[float]] = {s: [] for s in pipeline.STAGES}
    totals, statuses = [], []
    for frame in silhouettes:
        start = time.perf_counter()
        result = estimator(frame)
        totals.append(1000 * (time.perf_counter() - start))
        statuses.append(result.status)
        for s in pipeline.STAGES:
            if s in result.times_ms:
                stages[s].append(result.times_ms[s])
    ms = statistics.median(totals)
    return {
        "ms_per_frame": ms,
        "fps": 1000.0 / ms,
        "stage_ms": {s: statistics.median(v) for s, v in stages.items() if v},
        "frames": len(silhouettes),
        "data": label,
        "ok_frames": int(sum(s == "ok" for s in statuses)),
        "device": jax.default_backend(),
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out")
    args = parser.parse_args(argv)
    result = run(quick=args.quick)
    print(json.dumps(result, indent=2))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
