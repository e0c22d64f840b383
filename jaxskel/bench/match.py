"""Speed of end-node labelling (match.py) on one frame, and of one DTW against its peers.

Input (``--source``): ``synthetic`` (default), a posed body graph sampled along the bones of an
adult template (nodes every ~3 cm, 5 mm noise, two spurious branches; ~160 nodes padded to 256),
the graph the tests use; or ``cmu``, the pruned scooped graphs of one carved frame of each Table 1
sequence (:func:`jaxskel.bench.scoop.cmu_hulls`, needs the CMU data; ~45 nodes, padded to 64 rows as the
pipeline pads them), timed in turn. Everything is timed
after compilation, one call at a time, and reported as medians.

- ``jaxskel_ms``: one frame's labelling, :func:`jaxskel.match.label_graph` end to end with the
  default options (geodesics, D, C for three head hypotheses and the resized root's, Hungarian per
  hypothesis, rejection, left/right, neck and pelvis, results on the host);
- ``paper_options_ms``: the same with :data:`jaxskel.match.PAPER_OPTIONS` (one hypothesis, raw
  lengths, no rejection): the paper's plain method, the peer of the defaults' extra work;
- ``stage_*_us``: the default's parts (jitted geodesics + C; one SciPy Hungarian; jitted left/right
  + eq. 6; ``stage_rescaled_us``: the jitted resized C needed when a hypothesis other than the
  root wins);
- ``dtw_jax_us``: one call of :func:`jaxskel.dtw.dtw_cost` (a row of D against a template row,
  jitted, dispatch included); ``dtw_in_c_matrix_us``: one DTW's share of the vectorised C;
- ``dtw_numpy_us``: the same DTW as a plain NumPy/Python double loop;
- ``dtw_dtaidistance_us``: the same DTW in dtaidistance's C library (``distance_fast``,
  ``inner_dist="euclidean"``: the same recurrence and cost |a - b|).

Run: ``jaxskel bench --stages match`` or ``python -m jaxskel.bench.match [--quick] [--source synthetic|cmu] [--out FILE]``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import time
from pathlib import Path

import numpy as np

# The checkout holding the package (an editable install): its tests/ generate the synthetic graphs.
CHECKOUT = Path(__file__).resolve().parents[2]


def _test_helpers():
    """The synthetic body graphs of the checkout's tests/test_match.py (one generator for tests and
    benchmark); an installed package without the checkout benchmarks CMU frames only."""
    from jaxskel.errors import InputError

    path = CHECKOUT / "tests" / "test_match.py"
    if not path.is_file():
        raise InputError(
            f"bench match: the synthetic graphs come from the checkout's tests/test_match.py, not found at "
            f"{path}; run from a checkout, or with the CMU data in $JAXSKEL_DATA (then CMU frames are used)"
        )
    spec = importlib.util.spec_from_file_location("_match_test_helpers", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _median_us(fn, repeats: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times) * 1e6)


def _dtw_numpy(a, b):
    n, m = len(a), len(b)
    w = np.full((n + 1, m + 1), np.inf)
    w[0, 0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            w[i, j] = abs(a[i - 1] - b[j - 1]) + min(w[i - 1, j - 1], w[i - 1, j], w[i, j - 1])
    return w[n, m]


def _cmu_graphs():
    """(name, pruned scooped graph padded as the pipeline pads it, template descriptors) of one frame
    per Table 1 sequence."""
    import dataclasses

    from jaxskel import datasets, mocap, pipeline, scoop, skeleton, template_graph
    from jaxskel.bench import scoop as bench_scoop
    from jaxskel.prune import prune_graph

    options = pipeline.PipelineOptions()
    out = []
    for name, occupancy, grid in bench_scoop.cmu_hulls(1):
        skel, _ = mocap.load_cmu_trial(datasets.cmu_dir(), name.split("@")[0])
        graph = prune_graph(
            scoop.scoop_skeleton(occupancy, grid, options.scoop).graph, **dataclasses.asdict(options.prune)
        )
        td = template_graph.template_descriptors(skeleton.template_from_asf(skel))
        # Padded as the pipeline pads it: to the smallest of its sizes that holds the graph.
        out.append((name, graph.to_padded(pipeline.padded_size(graph.n_nodes, options.max_nodes)), td))
    return out


def _median_us_cycled(fns: dict, inputs: list, repeats: int) -> dict:
    """Median microseconds of each ``fns[k](*input)``, the functions and inputs taken in turn."""
    times: dict[str, list[float]] = {k: [] for k in fns}
    for fn in fns.values():
        for args in inputs:
            fn(*args)
            fn(*args)
    for _ in range(max(1, repeats // len(inputs))):
        for args in inputs:
            for k, fn in fns.items():
                start = time.perf_counter()
                fn(*args)
                times[k].append(time.perf_counter() - start)
    return {k: float(np.median(v) * 1e6) for k, v in times.items()}


def _inputs(source: str) -> list:
    """(name, padded graph, template descriptors) of the frames to label."""
    from jaxskel import template_graph

    if source == "synthetic":
        helpers = _test_helpers()
        template = helpers.adult_template()
        graph, _ = helpers.body_graph(template, np.random.default_rng(0), jitter=0.005, spurious=2)
        return [("synthetic", graph, template_graph.template_descriptors(template))]
    if source == "cmu":
        return _cmu_graphs()
    raise ValueError(f"run: source must be 'synthetic' or 'cmu', got {source!r}")


def _stage_us(graph, td, options, repeats: int) -> tuple:
    """(median microseconds of the default labelling's parts as label_graph runs them, on one frame; its geodesics)."""
    import jax

    from jaxskel.assign import head_hypotheses, hungarian, resized_costs
    from jaxskel.dtw import _cost_matrix_jit
    from jaxskel.sides import interior_and_sides

    param = float(options.cost_param)

    def stage_one():
        return head_hypotheses(
            graph,
            td,
            options.max_end_nodes,
            options.head_candidates,
            options.root_always_end,
            options.normalize_scale,
            options.scale_bounds,
            options.cost,
            param,
            None,
        )

    # head_hypotheses gives the sides stage only the geodesics it reads; D and the count are in `found`
    sides_geo, _, found = stage_one()
    count = int(found.count)
    costs = np.asarray(found.costs[0], np.float64)[:count]
    matrix = np.asarray(found.end_matrix, np.float32)
    assign = np.asarray(hungarian(costs, count, 0)[0], np.int32)
    c_matrix = _cost_matrix_jit
    c_matrix(found.end_matrix, found.count, td.rows, "abs", param, None)
    c_us = _median_us(
        lambda: jax.block_until_ready(c_matrix(found.end_matrix, found.count, td.rows, "abs", param, None)), repeats
    )
    return {
        "stage_geodesics_and_C_us": _median_us(lambda: jax.block_until_ready(stage_one()), repeats),
        "stage_hungarian_us": _median_us(lambda: hungarian(costs, count, 0), repeats),
        "stage_rescaled_us": _median_us(
            lambda: jax.block_until_ready(
                resized_costs(matrix, np.int32(count), td.rows, np.float32(1.05), options.cost, param, None)
            ),
            repeats,
        ),
        "stage_sides_and_interior_us": _median_us(
            lambda: jax.block_until_ready(
                interior_and_sides(
                    graph,
                    sides_geo,
                    td,
                    assign,
                    options.left_right,
                    options.arm_axis,
                    options.arm_anchor,
                    scale=np.float32(1.0),
                )
            ),
            repeats,
        ),
        "cost_matrix_us": c_us,
        "dtw_in_c_matrix_us": c_us / (options.max_end_nodes * 5),
    }, found


def _dtw_us(geo, td, repeats: int) -> dict:
    """One DTW, the head's row of D (all end nodes) against the template's HandL row: JAX, NumPy,
    dtaidistance."""
    import jax.numpy as jnp
    from dtaidistance import dtw as dtai

    from jaxskel import dtw

    count = int(geo.count)
    a = np.asarray(geo.end_matrix, np.float64)[1, :count].copy()
    b = np.asarray(td.rows, np.float64)[1].copy()
    a32, b32 = jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)
    dtw.dtw_cost(a32, b32)
    return {
        "dtw_jax_us": _median_us(lambda: dtw.dtw_cost(a32, b32).block_until_ready(), repeats),
        "dtw_numpy_us": _median_us(lambda: _dtw_numpy(a, b), repeats),
        "dtw_dtaidistance_us": _median_us(lambda: dtai.distance_fast(a, b, inner_dist="euclidean"), repeats),
        "dtw_lengths": [int(a.size), int(b.size)],
        "dtw_results_agree": bool(abs(float(dtw.dtw_cost(a32, b32)) - _dtw_numpy(a, b)) < 1e-4),
    }


def run(quick: bool = False, source: str = "synthetic") -> dict:
    """Time the labelling of one frame and one DTW; returns the stage's JSON entry (medians)."""
    import jax

    from jaxskel import match

    repeats = 50 if quick else 300
    options = match.MatchOptions()
    inputs = _inputs(source)
    frames = [(g, td) for _, g, td in inputs]
    whole = _median_us_cycled(
        {
            "default": lambda g, td: match.label_graph(g, td, options),
            "paper": lambda g, td: match.label_graph(g, td, match.PAPER_OPTIONS),
        },
        frames,
        repeats,
    )
    graph, td = frames[0]
    labels = match.label_graph(graph, td, options)
    stages, geo = _stage_us(graph, td, options, repeats)
    return {
        "jaxskel_ms": whole["default"] / 1e3,
        "paper_options_ms": whole["paper"] / 1e3,
        **stages,
        **_dtw_us(geo, td, repeats),
        "source": source,
        "inputs": [name for name, _, _ in inputs],
        "graph_nodes": int(np.sum(np.asarray(graph.mask))),
        "padded_nodes": int(graph.mask.shape[0]),
        "end_nodes": int(labels.num_end_nodes),
        "head_candidates": options.head_candidates,
        "status": labels.status,
        "repeats": repeats,
        "device": str(jax.devices()[0]),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    parser.add_argument(
        "--source",
        choices=("synthetic", "cmu"),
        default="synthetic",
        help="the input graph(s): synthetic (default) or scooped CMU frames (needs the data)",
    )
    parser.add_argument("--out", type=Path, help="write the JSON entry here")
    args = parser.parse_args(argv)
    result = run(quick=args.quick, source=args.source)
    width = max(len(k) for k in result)
    for key, value in result.items():
        print(f"{key:<{width}}  {value:.3f}" if isinstance(value, float) else f"{key:<{width}}  {value}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"match": result}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
