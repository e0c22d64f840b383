"""End-node labelling accuracy on real scooped CMU hulls.

Every ``--step``-th frame (frames 0, step, 2 step, ...; ``--offset K`` starts at frame K) of each
Table 1 sequence present in the CMU folder runs through render -> carve -> scoop -> prune -> match
(and :func:`jaxskel.rules.place_head`) exactly as :class:`jaxskel.pipeline.PoseEstimator`
chains them (the sequence's 10-camera ring rig of :func:`jaxskel.batch.sequence_rig`, the
pipeline's default carve, scoop and prune parameters, the subject's ASF template,
``template_descriptors(template)``); the fit is not run. The labels are then scored against the
mocap joints.

Definitions
-----------
- Ground truth: :func:`jaxskel.skeleton.cmu_joints` (``CMU_JOINT_MAP``): Head = top of the head,
  HandL/HandR = the knuckles (tip of ``lhand``/``rhand``), FootL/FootR = the ball of the foot
  (tip of ``lfoot``/``rfoot``).
- The five end joints are Head, HandL, HandR, FootL, FootR. Joint J is **labelled correctly** when
  the graph node labelled J exists (not -1: not rejected, not missing) and its position lies within
  ``TOLERANCE`` = 0.10 m (Euclidean, the paper's Table 1 radius) of ground-truth J.
- (a) **with left/right**: a frame is correct when all five joints are labelled correctly.
- (b) **ignoring left/right**: the node labelled J may instead lie within 0.10 m of J's mirror
  joint (HandL <-> HandR, FootL <-> FootR; the head is its own mirror): a hand labelled as the
  other hand counts as right. A frame is correct when all five are right in this sense.
- **Reachable**: the frame's pruned graph (its head node at the crown where the method labelled
  the head away from the root, :func:`jaxskel.rules.place_head`) has, for each of the five
  joints, some end node within 0.10 m of it. Only these frames can be labelled correctly (the
  labelling chooses among end nodes, it cannot create one); the share of reachable frames
  measures the graph, the accuracy among them the labelling.
- **Reachable before pruning**: the same test on the scooped graph before pruning (its root and
  every end node). It bounds what any pruning rule and any labelling of the graph's end nodes can
  reach: a joint with no end node within 0.10 m in the scooped graph has merged with the body in
  the hull, or scooping left it no branch. ``either_graph`` counts a joint reachable when either
  graph has such an end node (the pruned graph's head at the crown, as above).
- A frame whose carve is empty has no labels: it is wrong and not reachable.
- Also reported: how far eq. 6's neck and pelvis nodes lie from the mocap Neck (base of the
  neck) and Pelvis (the root) in the frames whose five end joints are right, and in how many
  frames the head came from a hypothesis other than the root (a raised hand was the highest voxel),
  how many frames were carved on the fallback grid (``fallback_frames``; each frame's record has
  its ``grid`` shape), and the graphs' own quality (``graph_quality``): how many have exactly five
  end nodes, and the distance from each true head, hand and foot to the nearest end node.
- Statuses: the pipeline's names (:mod:`jaxskel.pipeline`): the carve's ``outside_grid`` or
  ``extra_volume`` when it reported one, else the labelling's (``ok``, ``rejected``,
  ``too_few_end_nodes``, ...), ``empty`` without voxels, ``too_many_nodes`` above the padded size.

Each method is scored on the same graphs: ``default`` (``MatchOptions()``, straight-torso template),
``paper`` (:data:`jaxskel.match.PAPER_OPTIONS`, bone-path template: §3.1-3.3 as written, with the
left/right post-processing) and ``previous`` (the defaults before they were chosen on these graphs).

Run: ``python experiments/labelling_accuracy.py --step 100 --out FILE.json`` (about 200 frames,
a few minutes on two cores). ``--prune KEY=VALUE`` tries other pruning parameters (prune.prune_graph);
``--grid X Y Z`` another fine grid shape, carved alone (default the paper's 96 x 96 x 128 voxels of 15
mm, and :data:`jaxskel.rules.FALLBACK_GRID_SHAPE` for the frames that grid cuts; ``--no-fallback``:
the paper's grid alone).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

#: A label within this distance (metres) of its ground-truth joint is right (the paper's Table 1).
TOLERANCE = 0.10


def _methods():
    from jaxskel import match

    return {
        "default": (match.MatchOptions(), {}),
        "paper": (match.PAPER_OPTIONS, {"paths": "bones"}),
        # The earlier defaults (those of commit 9efa6ab), a baseline for the current ones.
        "previous": (
            match.MatchOptions(
                max_end_nodes=16,
                head_candidates=1,
                reject_ratio=0.8,
                reject_depth=0.15,
                arm_axis="hips",
                arm_anchor="partner",
                interior_hands=True,
                normalize_scale=True,
            ),
            {"paths": "bones"},
        ),
    }


def score_frame(positions, end_nodes, labelled, truth) -> dict:
    """Score one frame. ``positions`` (N, 3) graph nodes, ``end_nodes`` the graph's end nodes,
    ``labelled`` (5,) node per END_JOINT (-1 when none), ``truth`` (15, 3) ground-truth joints."""
    from jaxskel.skeleton import END_JOINTS, JOINT_INDEX, MIRROR

    target = truth[[JOINT_INDEX[j] for j in END_JOINTS]]
    mirror = truth[[JOINT_INDEX[MIRROR[j]] for j in END_JOINTS]]
    labelled = np.asarray(labelled)
    found = np.where((labelled >= 0)[:, None], positions[np.maximum(labelled, 0)], np.nan)
    own = np.linalg.norm(found - target, axis=1) < TOLERANCE  # NaN compares False
    either = own | (np.linalg.norm(found - mirror, axis=1) < TOLERANCE)
    ends = positions[np.asarray(end_nodes, dtype=np.int64)]
    reach = (
        np.linalg.norm(ends[:, None, :] - target[None, :, :], axis=-1).min(axis=0) < TOLERANCE
        if len(ends)
        else np.zeros(5, bool)
    )
    return {"joints_lr": own, "joints_any": either, "reachable": bool(np.all(reach)), "joints_reachable": reach}


def table1_sequences(cmu_dir: Path) -> list[str]:
    """The Table 1 sequences whose motion file is in the CMU folder ``cmu_dir``."""
    from jaxskel import datasets

    return [s for s in datasets.TABLE1_SEQUENCES if (cmu_dir / s.split("_")[0] / f"{s}.amc").is_file()]


def _pipeline_options(prune, grid_shape, fallback: bool):
    """The pipeline's default options with the ``prune`` overrides (checked as the config checks
    them: an unknown key or a wrong type is a ConfigError naming ``prune.KEY``) and the grids asked for."""
    from jaxskel import pipeline
    from jaxskel.config import build

    options = pipeline.PipelineOptions()
    params = build(pipeline.PruneParams, {**dataclasses.asdict(options.prune), **(prune or {})}, None, "prune.")
    options = dataclasses.replace(options, prune=params)
    if grid_shape is not None:  # one grid alone
        options = dataclasses.replace(options, grid_shape=tuple(int(n) for n in grid_shape), fallback_grid_shape=None)
    if not fallback:
        options = dataclasses.replace(options, fallback_grid_shape=None)
    return options


@dataclasses.dataclass
class _Sequence:
    """One sequence's mocap, its ring rig and the estimator whose stages the frames run through."""

    name: str
    rig: object
    positions: np.ndarray  # (F, J, 3) mocap joint positions, for rendering
    names: list
    truth: np.ndarray  # (F, 15, 3) ground-truth joints (skeleton.cmu_joints)
    estimator: object  # pipeline.PoseEstimator
    descriptors: dict  # method -> template descriptors


def _load_sequence(seq: str, cmu_dir: Path, n_cameras: int | None, options, methods: dict) -> _Sequence:
    """Load ``seq`` and build its rig (``n_cameras`` in the ring, default the config's), template,
    per-method template descriptors and estimator."""
    from jaxskel import batch, pipeline, skeleton, template_graph
    from jaxskel.config import DataConfig, ExperimentConfig, RigConfig

    rig_config = RigConfig() if n_cameras is None else RigConfig(n_cameras=n_cameras)
    cfg = ExperimentConfig(data=DataConfig(source="cmu", cmu_dir=str(cmu_dir), sequences=(seq,)), rig=rig_config)
    skel, positions, names = batch.load_sequence("cmu", seq, str(cmu_dir), 4.0)
    rig = batch.sequence_rig(cfg, positions)
    template = skeleton.template_from_asf(skel)
    descriptors = {name: template_graph.template_descriptors(template, **kw) for name, (_, kw) in methods.items()}
    estimator = pipeline.PoseEstimator(rig, template, options)
    return _Sequence(seq, rig, positions, names, skeleton.cmu_joints(positions, names), estimator, descriptors)


@dataclasses.dataclass
class _Tally:
    """What the frames add up to across sequences, and each frame's record."""

    per_sequence: dict  # sequence -> method -> _summary
    frames: list  # the per-frame records
    match_ms: dict  # method -> labelling times (ms)
    interior_m: dict  # method -> {"Neck": [...], "Pelvis": [...]}: eq. 6's nodes to the mocap joints
    scooped_reach: dict  # sequence -> Counter: frames, frames reachable before pruning, unreachable joints
    fallback_frames: int = 0  # frames carved on the fallback grid (the first grid cut them)
    five_ends: int = 0  # graphs with exactly five end nodes
    nearest_end_m: list = dataclasses.field(default_factory=list)  # true end joint -> nearest end node

    @classmethod
    def empty(cls, methods: dict) -> _Tally:
        return cls(
            per_sequence={},
            frames=[],
            match_ms={name: [] for name in methods},
            interior_m={name: {"Neck": [], "Pelvis": []} for name in methods},
            scooped_reach={},
        )


def _reachable_before_pruning(staged, truth) -> np.ndarray:
    """(5,) bool: whether the scooped graph (its root and every end node) has an end node within
    ``TOLERANCE`` of each end joint; all False without a scooped graph."""
    if staged.scooped is None or not staged.scooped.graph.n_nodes:
        return np.zeros(5, bool)
    scooped = staged.scooped.graph
    return score_frame(scooped.positions, scooped.end_nodes(), np.full(5, -1), truth)["joints_reachable"]


def _add_graph_quality(tally: _Tally, graph, truth) -> None:
    """The pruned graph's own quality, before any labelling: five end nodes or not, and each true
    end joint's distance to the nearest end node."""
    from jaxskel import skeleton
    from jaxskel.skeleton import END_JOINTS

    ends = graph.positions[graph.end_nodes()]
    targets = truth[[skeleton.JOINT_INDEX[j] for j in END_JOINTS]]
    tally.five_ends += len(ends) == 5
    if len(ends):
        tally.nearest_end_m.extend(np.linalg.norm(ends[:, None] - targets[None], axis=-1).min(axis=0).tolist())


def _label_and_score(staged, descriptors, opts, truth, crown_radius: float, match_ms: list):
    """Label the pruned graph with one method (its time appended to ``match_ms``), move a head
    labelled away from the root to its crown as the pipeline does, and score the five end labels."""
    from jaxskel import match, rules

    t0 = time.perf_counter()
    labels = match.label_graph(staged.padded, descriptors, opts, root_fill=staged.scooped.root_fill)
    match_ms.append(1000 * (time.perf_counter() - t0))
    placed = rules.place_head(staged.graph, labels, staged.carved.grid, crown_radius)
    return labels, score_frame(placed.positions, labels.end_nodes, labels.nodes[:5], truth)


def _count_method(c: Counter, score: dict, labels, status: str) -> None:
    """Add one labelled frame to a method's counts."""
    from jaxskel.skeleton import END_JOINTS

    c.update(frames=1, **{f"status:{status}": 1})
    c["correct_lr"] += bool(score["joints_lr"].all())
    c["correct_any_side"] += bool(score["joints_any"].all())
    if score["reachable"]:
        c["reachable"] += 1
        c["reachable_correct_lr"] += bool(score["joints_lr"].all())
        c["reachable_correct_any_side"] += bool(score["joints_any"].all())
    for j, joint in enumerate(END_JOINTS):
        c[f"wrong:{joint}"] += not bool(score["joints_lr"][j])
        c[f"unreachable:{joint}"] += not bool(score["joints_reachable"][j])
    c["head_switched"] += labels.hypothesis > 0


def _add_interior_errors(interior_m: dict, graph, labels, truth) -> None:
    """How far eq. 6's neck and pelvis nodes lie from the mocap Neck and Pelvis."""
    from jaxskel import skeleton

    for k, joint in ((5, "Neck"), (6, "Pelvis")):
        interior_m[joint].append(
            float(np.linalg.norm(graph.positions[labels.nodes[k]] - truth[skeleton.JOINT_INDEX[joint]]))
        )


def _evaluate_frame(sequence: _Sequence, frame: int, methods: dict, options, counts: dict, tally: _Tally) -> dict:
    """Run one frame through render -> carve -> scoop -> prune, label it with every method, add it
    to the counts and return its record."""
    from jaxskel import pipeline, render
    from jaxskel.skeleton import END_JOINTS

    truth = sequence.truth[frame]
    silhouettes = render.render_silhouettes(sequence.rig, sequence.positions[frame], sequence.names)
    staged = sequence.estimator.skeletal_graph(silhouettes)
    carve_status = pipeline.CARVE_STATUS[staged.carved.status]
    record = {"sequence": sequence.name, "frame": frame, "carve": carve_status, "grid": list(staged.carved.grid.shape)}
    tally.fallback_frames += tuple(staged.carved.grid.shape) != tuple(options.grid_shape)
    raw = tally.scooped_reach[sequence.name]
    raw["frames"] += 1
    near = _reachable_before_pruning(staged, truth)
    raw["reachable"] += bool(near.all())
    raw.update({f"unreachable:{joint}": 1 for joint, ok in zip(END_JOINTS, near) if not ok})
    record["reachable_before_pruning"] = near.tolist()
    if staged.graph is not None:
        _add_graph_quality(tally, staged.graph, truth)
    if staged.padded is None:  # no graph to label: every method gets the stage's status
        raw["reachable_either"] += bool(near.all())
        for name in methods:
            counts[name].update(frames=1, **{f"status:{staged.status}": 1})
        record.update({name: {"status": staged.status} for name in methods})
        return record
    for name, (opts, _) in methods.items():
        labels, score = _label_and_score(
            staged, sequence.descriptors[name], opts, truth, options.scoop.crown_radius, tally.match_ms[name]
        )
        status = carve_status if carve_status != "ok" else labels.status
        _count_method(counts[name], score, labels, status)
        if score["joints_lr"].all():  # eq. 6's nodes, where the end nodes are right
            _add_interior_errors(tally.interior_m[name], staged.graph, labels, truth)
        if name == "default":  # either graph: a head the pipeline moves to its crown counts
            raw["reachable_either"] += bool((near | score["joints_reachable"]).all())
        record[name] = {
            "status": status,
            "labels": labels.nodes[:5].tolist(),
            "reachable": score["reachable"],
            "lr": score["joints_lr"].tolist(),
            "any_side": score["joints_any"].tolist(),
            "hypothesis": labels.hypothesis,
        }
    return record


def _evaluate_sequence(sequence: _Sequence, frames, methods: dict, options, tally: _Tally) -> dict:
    """Evaluate the ``frames`` of one sequence; returns each method's summary of them."""
    counts = {name: Counter() for name in methods}
    tally.scooped_reach[sequence.name] = Counter()
    for frame in frames:
        tally.frames.append(_evaluate_frame(sequence, frame, methods, options, counts, tally))
    return {name: _summary(c) for name, c in counts.items()}


def _definition(step: int, offset: int, n_cameras: int | None, options) -> dict:
    """The result's ``definition``: what was evaluated, and how."""
    from jaxskel.config import RigConfig

    return {
        "tolerance_m": TOLERANCE,
        "step": step,
        "grid_shape": list(options.grid_shape),
        "offset": offset,
        "n_cameras": RigConfig().n_cameras if n_cameras is None else n_cameras,
        "fallback_grid_shape": None if options.fallback_grid_shape is None else list(options.fallback_grid_shape),
        "frames": "offset, offset + step, offset + 2 step, ... of each sequence",
        "prune": dataclasses.asdict(options.prune),
        "methods": {
            "default": "MatchOptions()",
            "paper": "PAPER_OPTIONS, paths='bones'",
            "previous": "the defaults of commit 9efa6ab: MatchOptions(max_end_nodes=16, head_candidates=1, "
            "reject_ratio=0.8, reject_depth=0.15, arm_axis='hips', arm_anchor='partner', "
            "interior_hands=True, normalize_scale=True), paths='bones'",
        },
    }


def _graph_quality(tally: _Tally) -> dict:
    """The result's ``graph_quality``: the graphs' own figures, and the bound before pruning."""
    from jaxskel.skeleton import END_JOINTS

    raw = sum(tally.scooped_reach.values(), Counter())
    nearest = tally.nearest_end_m
    return {
        "five_end_nodes": tally.five_ends,
        "frames": len(tally.frames),
        "reachable_before_pruning": {
            "frames": raw["reachable"],
            "share": raw["reachable"] / raw["frames"] if raw["frames"] else float("nan"),
            "unreachable": {j: raw[f"unreachable:{j}"] for j in END_JOINTS},
            "either_graph": raw["reachable_either"],
            "sequences": {
                s: {"frames": c["frames"], "reachable": c["reachable"]} for s, c in tally.scooped_reach.items()
            },
        },
        "nearest_end_node_m": {
            "median": float(np.median(nearest)) if nearest else None,
            "p95": float(np.percentile(nearest, 95)) if nearest else None,
        },
    }


def _interior_errors(interior_m: dict) -> dict:
    """The result's ``interior_error_m``: per method and joint, the median, 90th percentile and count."""
    return {
        name: {
            j: {"median": float(np.median(e)), "p90": float(np.percentile(e, 90)), "n": len(e)}
            for j, e in v.items()
            if e
        }
        for name, v in interior_m.items()
    }


def _result(tally: _Tally, methods: dict, definition: dict, start: float) -> dict:
    """The JSON-ready summary of the tallied frames."""
    per_seq = tally.per_sequence
    total = {
        name: _summary(
            sum((Counter({k: v for k, v in per_seq[s][name]["counts"].items()}) for s in per_seq), Counter())
        )
        for name in methods
    }
    return {
        "definition": definition,
        "sequences": per_seq,
        "total": total,
        "fallback_frames": tally.fallback_frames,
        "graph_quality": _graph_quality(tally),
        "match_ms_median": {name: float(np.median(v)) if v else None for name, v in tally.match_ms.items()},
        "interior_error_m": _interior_errors(tally.interior_m),
        "wall_s": time.perf_counter() - start,
        "frames": tally.frames,
    }


def _print_progress(seq: str, summary: dict, seconds: float) -> None:
    print(
        f"{seq}: {summary['frames']} frames, all five right {summary['share_lr']:.1%} "
        f"(any side {summary['share_any_side']:.1%}), reachable {summary['reachable']}, {seconds:.0f} s",
        file=sys.stderr,
        flush=True,
    )


def run(
    step: int = 100,
    sequences=None,
    cmu_dir=None,
    prune=None,
    progress: bool = True,
    grid_shape=None,
    offset: int = 0,
    fallback: bool = True,
    n_cameras: int | None = None,
) -> dict:
    """Evaluate the methods on every ``step``-th frame; returns the JSON-ready summary."""
    from jaxskel import datasets

    cmu_dir = Path(cmu_dir) if cmu_dir else datasets.cmu_dir()
    if sequences is None:
        sequences = table1_sequences(cmu_dir)
    options = _pipeline_options(prune, grid_shape, fallback)
    methods = _methods()
    tally = _Tally.empty(methods)
    start = time.perf_counter()
    for seq in sequences:
        sequence = _load_sequence(seq, cmu_dir, n_cameras, options, methods)
        t_seq = time.perf_counter()
        frames = range(offset, sequence.positions.shape[0], step)
        tally.per_sequence[seq] = _evaluate_sequence(sequence, frames, methods, options, tally)
        if progress:
            _print_progress(seq, tally.per_sequence[seq]["default"], time.perf_counter() - t_seq)
    return _result(tally, methods, _definition(step, offset, n_cameras, options), start)


def _summary(c: Counter) -> dict:
    n = c["frames"]
    reach = c["reachable"]

    def share(k, d):
        return c[k] / d if d else float("nan")

    return {
        "frames": n,
        "correct_lr": c["correct_lr"],
        "correct_any_side": c["correct_any_side"],
        "share_lr": share("correct_lr", n),
        "share_any_side": share("correct_any_side", n),
        "reachable": reach,
        "share_reachable": share("reachable", n),
        "reachable_share_lr": share("reachable_correct_lr", reach),
        "reachable_share_any_side": share("reachable_correct_any_side", reach),
        "head_switched": c["head_switched"],
        "status": {k.split(":", 1)[1]: v for k, v in sorted(c.items()) if k.startswith("status:")},
        "wrong": {k.split(":", 1)[1]: v for k, v in c.items() if k.startswith("wrong:")},
        "unreachable": {k.split(":", 1)[1]: v for k, v in c.items() if k.startswith("unreachable:")},
        "counts": dict(c),
    }


def table(result: dict, method: str = "default") -> str:
    """A Markdown table of one method's figures per sequence and in total."""
    lines = [
        "| sequence | frames | all five, L/R | all five, any side | reachable | among reachable: L/R | any side | statuses |",
        "|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    rows = [(s, v[method]) for s, v in result["sequences"].items()] + [("**total**", result["total"][method])]
    for name, r in rows:
        status = ", ".join(f"{k} {v}" for k, v in r["status"].items())
        lines.append(
            f"| {name} | {r['frames']} | {r['share_lr']:.1%} | {r['share_any_side']:.1%} | "
            f"{r['reachable']} ({r['share_reachable']:.0%}) | {r['reachable_share_lr']:.1%} | "
            f"{r['reachable_share_any_side']:.1%} | {status} |"
        )
    return "\n".join(lines)


def _prune_overrides(items) -> dict:
    """``--prune KEY=VALUE`` items as a mapping, the values read as YAML (as ``jaxskel run --set``)."""
    import yaml

    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--prune {item!r}: expected KEY=VALUE")
        out[key] = yaml.safe_load(value)
    return out


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--step", type=int, default=100, help="evaluate every STEP-th frame (default 100)")
    parser.add_argument("--sequences", nargs="*", help="sequence names (default: the Table 1 sequences present)")
    parser.add_argument("--cmu-dir", help="the CMU folder (default: jaxskel.datasets.cmu_dir())")
    parser.add_argument(
        "--prune",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a prune_graph parameter (prune_factor, min_length, min_end_nodes, rise_weight, "
        "upper_body); repeatable",
    )
    parser.add_argument(
        "--offset",
        type=int,
        default=0,
        help="start at this frame (default 0): --step 20 --offset 10 gives frames none of the "
        "--step 20 (or 100) run has, to check a choice made on those on other frames",
    )
    parser.add_argument(
        "--grid",
        type=int,
        nargs=3,
        metavar=("X", "Y", "Z"),
        help="the fine grid's shape in voxels, carved alone (default: the paper's 96 96 128, and "
        "the pipeline's fallback grid for the frames it cuts)",
    )
    parser.add_argument(
        "--no-fallback",
        action="store_true",
        help="carve on the paper's grid alone, without the fallback grid for the frames it cuts",
    )
    parser.add_argument(
        "--cameras",
        type=int,
        metavar="N",
        help="cameras in the ring rig (default: the config's 10, as in configs/table1.yaml)",
    )
    parser.add_argument("--out", type=Path, help="write the JSON summary (with per-frame records) here")
    return parser


def _check_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse out-of-range options before any frame is rendered."""
    if args.cameras is not None and args.cameras < 1:
        parser.error("--cameras must be at least 1")
    if args.step < 1:
        parser.error("--step must be at least 1")
    if args.offset < 0:
        parser.error("--offset must be at least 0")
    if args.grid is not None and min(args.grid) < 1:
        parser.error("--grid: each side must be a positive number of voxels")


def _print_method(result: dict, method: str) -> None:
    """One method's table, eq. 6's node errors, head switches and unreachable joints."""
    print(
        f"\n{method} ({result['definition']['methods'][method]}), match median "
        f"{result['match_ms_median'][method]:.2f} ms/frame"
    )
    print(table(result, method))
    inner = result["interior_error_m"][method]
    if inner:
        print(
            "eq. 6 nodes where all five are right: "
            + ", ".join(
                f"{j} median {100 * v['median']:.1f} cm (90 % {100 * v['p90']:.1f} cm)" for j, v in inner.items()
            )
        )
    total = result["total"][method]
    print(
        f"head taken from another hypothesis than the root: {total['head_switched']} frames; "
        "frames without an end node within 10 cm of: " + ", ".join(f"{j} {v}" for j, v in total["unreachable"].items())
    )


def _print_graph_quality(result: dict) -> None:
    """The graphs' own quality, the bound before pruning, the fallback frames and the wall time."""
    quality = result["graph_quality"]
    near = quality["nearest_end_node_m"]
    if near["median"] is not None:
        print(
            f"\ngraphs with exactly five end nodes: {quality['five_end_nodes']} of {quality['frames']}; a true head, "
            f"hand or foot to the nearest end node: median {100 * near['median']:.1f} cm, 95th percentile "
            f"{100 * near['p95']:.1f} cm"
        )
    before = quality["reachable_before_pruning"]
    print(
        f"reachable before pruning (the scooped graph has an end node within 10 cm of all five): {before['frames']} "
        f"of {quality['frames']} ({before['share']:.1%}); frames without one near: "
        + ", ".join(f"{j} {v}" for j, v in before["unreachable"].items())
        + f"; in the scooped or the pruned graph (its head at the crown): {before['either_graph']}"
    )
    print(f"frames carved on the fallback grid: {result['fallback_frames']}; wall time {result['wall_s']:.0f} s")


def main(argv=None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    _check_args(parser, args)
    from jaxskel.errors import ConfigError

    try:
        result = run(
            args.step,
            args.sequences,
            args.cmu_dir,
            _prune_overrides(args.prune),
            grid_shape=args.grid,
            offset=args.offset,
            fallback=not args.no_fallback,
            n_cameras=args.cameras,
        )
    except ConfigError as err:
        parser.error(f"--prune: {err}")
    for method in result["total"]:
        _print_method(result, method)
    _print_graph_quality(result)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
