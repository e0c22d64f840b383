"""Study: choose among pruning variants by how much of the hull the fitted skeleton leaves out.

Beyond the paper, offline (not in the estimator). Pruning keeps five end nodes, and on a folded
arm it often keeps the elbow's stub instead of the hand (see the README's *End-node labelling*).
This study asks whether the carved hull itself can tell: for every ``--step``-th frame of each
Table 1 sequence (10 cameras, the pipeline's defaults) it

1. prunes the scooped graph to six end nodes instead of five, and makes one variant per droppable
   end branch (:func:`jaxskel.prune.drop_branch`); the pipeline's own five-end graph is variant 0;
2. labels each variant and fits the skeleton to it, as :class:`jaxskel.pipeline.PoseEstimator`
   does (the head at its crown, the fit with the template's bone lengths);
3. counts the hull's voxels that lie more than ``MARGIN`` outside every bone's capsule (the
   radii of ``BONE_RADII``), the hull the skeleton leaves unexplained;
4. keeps variant 0 unless another leaves at least ``--min-gain`` (a share) fewer voxels
   unexplained, and scores the five end joints with ``labelling_accuracy.py``'s rules (within 10 cm).

It prints, for the pipeline's graphs, the chosen variants and the best variant in hindsight, how
many frames have head, hands and feet all right. Each frame costs up to seven labellings and fits.
Run: ``python experiments/hull_variants.py --step 20 [--offset 10] [--out FILE.json]`` (about 3.5
minutes on two cores).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

#: A hull voxel farther than this (metres) outside every bone's capsule is unexplained (3 voxels).
MARGIN = 0.045
#: Capsule radius (metres) of each bone, by its child joint: the torso, head and limbs of an adult.
BONE_RADII = {
    "Neck": 0.13,
    "Head": 0.09,
    "ShoulderL": 0.06,
    "ShoulderR": 0.06,
    "ElbowL": 0.05,
    "ElbowR": 0.05,
    "HandL": 0.04,
    "HandR": 0.04,
    "HipL": 0.10,
    "HipR": 0.10,
    "KneeL": 0.08,
    "KneeR": 0.08,
    "FootL": 0.05,
    "FootR": 0.05,
}


def unexplained_voxels(joints: np.ndarray, centres: np.ndarray, margin: float = MARGIN) -> int:
    """How many of the voxel ``centres`` (V, 3) lie more than ``margin`` outside every bone's
    capsule (segment between its two ``joints`` (15, 3), radius :data:`BONE_RADII`)."""
    from jaxskel.skeleton import BONES, JOINTS

    outside = np.full(len(centres), np.inf)
    for parent, child in BONES:
        a, b = joints[parent], joints[child]
        ab = b - a
        t = np.clip((centres - a) @ ab / max(float(ab @ ab), 1e-12), 0.0, 1.0)
        distance = np.linalg.norm(centres - (a + t[:, None] * ab), axis=1) - BONE_RADII[JOINTS[child]]
        outside = np.minimum(outside, distance)
    return int(np.count_nonzero(outside > margin))


def _hull_centres(carved) -> np.ndarray:
    """(V, 3) the centres of the carved hull's voxels."""
    grid = carved.grid
    return np.asarray(grid.origin) + (np.argwhere(np.asarray(carved.occupancy)) + 0.5) * grid.voxel_size


def _variant_graphs(staged, prune: dict) -> list:
    """The pipeline's pruned graph, then one graph per droppable end branch of the scooped graph
    pruned to six end nodes (none when it has fewer: nothing to choose)."""
    from jaxskel.errors import InputError
    from jaxskel.prune import drop_branch, prune_graph

    six = prune_graph(staged.scooped.graph, **{**prune, "min_end_nodes": 6})
    graphs = [staged.graph]
    ends = [int(e) for e in six.end_nodes() if e != 0]
    if len(ends) >= 5:  # six end nodes with the root (the head)
        for end in ends:
            try:
                graphs.append(drop_branch(six, end))
            except InputError:  # the end of the root's own branch: not a branch pruning takes
                continue
    return graphs


def _score_variant(estimator, staged, graph, truth: np.ndarray, centres: np.ndarray) -> dict:
    """Label one variant graph and fit the skeleton to it as the pipeline does (the head at its
    crown); whether its five end joints are right, and how many hull voxels the fit leaves
    unexplained (None when nothing was labelled)."""
    from experiments import labelling_accuracy as labelling  # its scoring rules, within 10 cm
    from jaxskel import match, pipeline, rules

    options, grid = estimator.options, staged.carved.grid
    padded = graph.to_padded(pipeline.padded_size(graph.n_nodes, options.max_nodes))
    labels = match.label_graph(padded, estimator.descriptors, options.match, root_fill=staged.scooped.root_fill)
    variant = dataclasses.replace(staged, graph=graph)  # the fit's elbows look for the stubs this variant pruned
    placed = rules.place_head(graph, labels, grid, options.scoop.crown_radius)
    if placed is not graph:
        graph, padded = placed, placed.to_padded(padded.positions.shape[0])
    score = labelling.score_frame(graph.positions, labels.end_nodes, labels.nodes[:5], truth)
    right = bool(score["joints_lr"].all())
    if not (labels.nodes >= 0).any():
        return {"right": right, "unexplained": None}
    joints, _ = estimator._fit(variant, graph, padded, labels)
    return {"right": right, "unexplained": unexplained_voxels(joints, centres)}


def _sequence_frames(seq: str, cmu_dir: Path, step: int, offset: int, options) -> list[dict]:
    """Every ``step``-th frame of ``seq`` from ``offset``: its record with the scored variants
    (none where the frame has no graph to label)."""
    from jaxskel import batch, pipeline, render, skeleton
    from jaxskel.config import DataConfig, ExperimentConfig

    config = ExperimentConfig(data=DataConfig(source="cmu", cmu_dir=str(cmu_dir), sequences=(seq,)))
    skel, positions, names = batch.load_sequence("cmu", seq, str(cmu_dir), 4.0)
    rig = batch.sequence_rig(config, positions)
    estimator = pipeline.PoseEstimator(rig, skeleton.template_from_asf(skel), options)
    truth_all = skeleton.cmu_joints(positions, names)
    prune = dataclasses.asdict(options.prune)
    records = []
    for frame in range(offset, positions.shape[0], step):
        staged = estimator.skeletal_graph(render.render_silhouettes(rig, positions[frame], names))
        record = {"sequence": seq, "frame": frame, "variants": []}
        records.append(record)
        if staged.padded is None:
            continue
        centres = _hull_centres(staged.carved)
        for graph in _variant_graphs(staged, prune):
            record["variants"].append(_score_variant(estimator, staged, graph, truth_all[frame], centres))
    return records


def _choose_variants(frames: list[dict], min_gain: float) -> dict:
    """Keep variant 0 unless another leaves at least ``min_gain`` (a share) fewer voxels unexplained;
    marks each frame's ``chosen_right`` and counts the frames right with the pipeline's graph, the
    chosen variant and the best variant in hindsight."""
    counts = {"frames": len(frames), "pipeline": 0, "chosen": 0, "best_in_hindsight": 0, "switched": 0}
    for record in frames:
        variants = record["variants"]
        if not variants:
            continue
        pick = variants[0]
        scored = [v for v in variants if v["unexplained"] is not None]
        if pick["unexplained"] is not None and len(scored) > 1:
            best = min(scored, key=lambda v: v["unexplained"])
            if pick["unexplained"] - best["unexplained"] >= min_gain * max(pick["unexplained"], 1):
                pick = best
                counts["switched"] += 1
        record["chosen_right"] = pick["right"]
        counts["pipeline"] += variants[0]["right"]
        counts["chosen"] += pick["right"]
        counts["best_in_hindsight"] += any(v["right"] for v in variants)
    return counts


def run(step: int = 20, offset: int = 0, min_gain: float = 0.3, sequences=None, progress: bool = True) -> dict:
    """Score the variants of every ``step``-th frame and choose among them; returns the JSON-ready summary."""
    from experiments import labelling_accuracy as labelling
    from jaxskel import datasets, pipeline

    cmu_dir = datasets.cmu_dir()
    if sequences is None:
        sequences = labelling.table1_sequences(cmu_dir)
    options = pipeline.PipelineOptions()
    frames, start = [], time.perf_counter()
    for seq in sequences:
        frames.extend(_sequence_frames(seq, cmu_dir, step, offset, options))
        if progress:
            print(
                f"{seq}: {len(frames)} frames so far, {time.perf_counter() - start:.0f} s", file=sys.stderr, flush=True
            )
    counts = _choose_variants(frames, min_gain)
    return {
        "definition": {
            "step": step,
            "offset": offset,
            "min_gain": min_gain,
            "margin_m": MARGIN,
            "bone_radii_m": BONE_RADII,
            "tolerance_m": labelling.TOLERANCE,
        },
        "counts": counts,
        "wall_s": time.perf_counter() - start,
        "frames": frames,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--step", type=int, default=20, help="every STEP-th frame (default 20)")
    parser.add_argument("--offset", type=int, default=0, help="start at this frame (default 0)")
    parser.add_argument(
        "--min-gain",
        type=float,
        default=0.3,
        help="share of the unexplained voxels another variant must save to be chosen (default 0.3)",
    )
    parser.add_argument("--sequences", nargs="*", help="sequence names (default: the Table 1 sequences present)")
    parser.add_argument("--out", type=Path, help="write the JSON summary (with per-frame records) here")
    args = parser.parse_args(argv)
    if args.step < 1 or args.offset < 0:
        parser.error("--step must be at least 1 and --offset at least 0")
    if not 0 <= args.min_gain <= 1:
        parser.error("--min-gain must be a share in [0, 1]")
    result = run(args.step, args.offset, args.min_gain, args.sequences)
    c = result["counts"]
    print(
        f"{c['frames']} frames: head, hands and feet all right with the pipeline's graph {c['pipeline']}, "
        f"with the variant chosen by the hull {c['chosen']} ({c['switched']} switched), with the best variant "
        f"in hindsight {c['best_in_hindsight']}; {result['wall_s']:.0f} s"
    )
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
