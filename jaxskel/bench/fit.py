"""Benchmark of the skeleton fit (fit.py): time per frame after compilation, steps, accuracy.

Input: graphs sampled every 3 cm along known poses of a hand-made adult template (1 cm jitter on
every node), padded to 256 nodes, labels at the graph's nodes for the seven labelled joints,
initialisation from the labels with the graph (:func:`jaxskel.fit_init.init_joints_from_labels`).

Measured in one process on the same frames (medians over frames and repeats; the CPU is shared, so
medians, never means):

- ``jaxskel_ms``: :func:`jaxskel.fit.fit_skeleton`, one frame per call (the public entry point).
- ``batched_ms``: per frame, ``fit_batch(..., vectorize=True)`` (``vmap``); ``mapped_ms``: per frame,
  ``fit_batch`` (``lax.map``, the default).
- ``init_ms``: :func:`jaxskel.fit_init.init_joints_from_labels` with the graph.
- ``solvers``: each optimistix solver (Levenberg-Marquardt with Cholesky normal equations or QR,
  Gauss-Newton, dogleg): ms per frame, median steps, frames with a joint more than 5 cm off, median error.
- ``scipy_lm_ms``: peer, SciPy's MINPACK Levenberg-Marquardt (``least_squares(method="lm")``) on the
  same residuals (jitted JAX residual and Jacobian called from SciPy) at the same tolerances
  (:func:`scipy_tolerances`: ``FitParams.rtol`` as ``xtol`` and ``ftol``); ``scipy_lm`` holds its
  tolerances, accuracy (as ``solvers``') and median function / Jacobian evaluations.
- ``cmu``, with ``--source cmu`` (needs the CMU data): the same fit on what the pipeline hands it on
  real frames, two of each Table 1 sequence (the paper's 10-camera ring, the carve on a grid centred under the root,
  scoop, prune, match with the pipeline's options, the initialisation from the labels): ``ms``
  (:func:`jaxskel.fit.fit_skeleton` with the pipeline's ``FitParams``), ``init_ms``, median
  ``n_steps`` and ``median_error_mm`` against the mocap joints. Real graphs are noisier than the
  synthetic ones and their fits take more steps.

Run ``jaxskel bench --stages fit`` or ``python -m jaxskel.bench.fit [--quick] [--source synthetic|cmu] [--out FILE]``.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxskel import fit, fit_init
from jaxskel.skeleton import Template, random_pose, symmetric_template

# A frame counts as failed when a joint is farther than this from the truth: with 1 cm of jitter on
# the graph's nodes the fitted joints are off by ~1 cm (median) and up to ~3 cm, so this flags wrong
# local minima (a limb on the wrong branch, a flipped torso), not the noise.
POSE_FAIL_M = 0.05
NOISE_M = 0.01


def adult_template() -> Template:
    return symmetric_template(
        {
            "Head": (0.0, 0.0, 1.75),
            "Neck": (0.0, 0.0, 1.50),
            "Pelvis": (0.0, 0.0, 1.00),
            "ShoulderL": (0.18, 0.0, 1.47),
            "ElbowL": (0.22, 0.0, 1.18),
            "HandL": (0.25, 0.0, 0.92),
            "HipL": (0.10, 0.0, 0.95),
            "KneeL": (0.10, 0.02, 0.52),
            "FootL": (0.10, 0.0, 0.08),
        },
        name="adult",
    )


def make_frames(n: int, seed: int = 0, noise: float = NOISE_M):
    template = adult_template()
    rng = np.random.default_rng(seed)
    poses, graphs, labelled = [], [], []
    for i in range(n):
        pose = random_pose(rng, template)
        sg = fit.sample_graph_from_joints(pose, noise=noise, seed=seed * 1000 + i)
        poses.append(pose)
        graphs.append(sg.graph)
        labelled.append(jnp.asarray(sg.labelled))
    inits = [fit_init.init_joints_from_labels(lab, template, g) for lab, g in zip(labelled, graphs, strict=True)]
    return template, poses, graphs, labelled, inits


def _interleaved_ms(calls: dict, reps: int) -> dict:
    """Median ms of each zero-argument callable, measured round robin (the CPU is shared with other
    work whose load drifts: interleaving gives every variant the same conditions)."""
    for fn in calls.values():
        jax.block_until_ready(fn())  # compile / warm up
    times: dict[str, list[float]] = {name: [] for name in calls}
    for _ in range(reps):
        for name, fn in calls.items():
            t = time.perf_counter()
            jax.block_until_ready(fn())
            times[name].append(time.perf_counter() - t)
    return {name: 1e3 * float(np.median(t)) for name, t in times.items()}


def _frames_ms(fns: dict, n_frames: int, reps: int) -> dict:
    """Median ms per frame of each ``fn(i)``, round robin over variants, one frame after another."""
    calls = {(name, i): (lambda fn=fn, i=i: fn(i)) for name, fn in fns.items() for i in range(n_frames)}
    per_call = _interleaved_ms(calls, reps)
    return {name: float(np.median([per_call[(name, i)] for i in range(n_frames)])) for name in fns}


def _accuracy(results, poses):
    errors = [np.linalg.norm(np.asarray(r.joints) - p, axis=1) for r, p in zip(results, poses, strict=True)]
    return {
        "median_error_mm": 1e3 * float(np.median(np.concatenate(errors))),
        "failed_frames": int(sum(e.max() > POSE_FAIL_M for e in errors)),
        "n_steps": float(np.median([int(r.n_steps) for r in results])),
        "not_successful": int(sum(int(r.result) != 0 for r in results)),
    }


def scipy_tolerances(params: fit.FitParams) -> dict:
    """``scipy.optimize.least_squares`` tolerances for the termination of ``params``.

    optimistix stops after a step that changed every parameter by less than ``atol + rtol * |y|``
    and every residual by less than ``atol + rtol * |r|`` (both; ``atol`` scaled as the solve
    scales residuals). SciPy stops when the step is small relative to the parameters,
    ``|dx| < xtol * (xtol + |x|)``, or the cost fell by less than ``ftol`` of itself (either), or
    the scaled gradient is below ``gtol``. Both relative tests get ``rtol``: the step test is
    optimistix's parameter test in norm form, and a change of every residual by at most ``rtol`` of
    itself changes the cost by at most about ``2 rtol`` of itself, so ``ftol = rtol`` is the
    stricter reading of the residual test. ``gtol`` stays at SciPy's default (optimistix has no
    gradient test). ``atol`` has no SciPy counterpart; it matters only for values near zero.
    """
    rtol = float(params.rtol)  # type: ignore[arg-type]  # Real[ArrayLike, ""]: no complex at runtime
    return {"xtol": rtol, "ftol": rtol, "gtol": 1e-8}


def _scipy_peer(template, graphs, labelled, inits, n_frames: int, params: fit.FitParams | None = None):
    """SciPy's MINPACK LM on the same residuals (jitted residual and Jacobian, fixed candidates) at
    the tolerances of ``params`` (:func:`scipy_tolerances`): returns ``fn(i)`` solving frame i, which
    also records each solve's function and Jacobian evaluations in ``fn.evaluations``."""
    from scipy.optimize import least_squares

    params = fit.FitParams() if params is None else params
    lengths = jnp.asarray(template.bone_lengths, jnp.float32)
    prepare = jax.jit(lambda g, i, lab: fit._prepare_args(g, lengths, i, lab, jnp.ones(7, bool), params))
    k = params.samples_per_bone
    res_fn = jax.jit(lambda y, a: jnp.concatenate(fit._residual_parts(y, a, k)[2]))
    jac_fn = jax.jit(jax.jacfwd(lambda y, a: jnp.concatenate(fit._residual_parts(y, a, k)[2])))
    setups = [prepare(g, i, lab) for g, i, lab in zip(graphs[:n_frames], inits, labelled, strict=True)]
    tolerances = scipy_tolerances(params)

    def solve(i):
        args, y0 = setups[i]
        out = least_squares(
            lambda y: np.asarray(res_fn(y.astype(np.float32), args), np.float64),
            np.asarray(y0, np.float64),
            method="lm",
            jac=lambda y: np.asarray(jac_fn(y.astype(np.float32), args), np.float64),
            **tolerances,
        )
        solve.evaluations[i] = (int(out.nfev), int(out.njev or 0))
        return jnp.asarray(out.x, jnp.float32), args

    solve.evaluations = {}  # type: ignore[attr-defined]  # a function attribute, read by _scipy_accuracy
    return solve


def _scipy_accuracy(solve, poses, n_frames: int, k: int) -> dict:
    """The SciPy peer's joints against the truth, and its evaluations, as :func:`_accuracy` reports ours."""
    errors = []
    for i in range(n_frames):
        y, args = solve(i)
        joints = np.asarray(fit._residual_parts(y, args, k)[0])
        errors.append(np.linalg.norm(joints - poses[i], axis=1))
    return {
        "median_error_mm": 1e3 * float(np.median(np.concatenate(errors))),
        "failed_frames": int(sum(e.max() > POSE_FAIL_M for e in errors)),
        "nfev": float(np.median([solve.evaluations[i][0] for i in range(n_frames)])),
        "njev": float(np.median([solve.evaluations[i][1] for i in range(n_frames)])),
    }


def cmu_frames(n_per_sequence: int = 2) -> list[dict]:
    """Fit inputs of real frames, as the pipeline builds them (``name``, ``graph``, ``template``,
    ``init``, ``labelled``, ``mask``, ``left_axis``, ``shoulder_axis``, mocap ``truth``), for frames
    labelled ``ok``."""
    from jaxskel import datasets, match, mocap, pipeline, rules, skeleton, template_graph
    from jaxskel.bench import scoop as bench_scoop
    from jaxskel.prune import prune_graph
    from jaxskel.scoop import scoop_skeleton

    options = pipeline.PipelineOptions()
    out = []
    for seq in datasets.TABLE1_SEQUENCES:
        skel, motion = mocap.load_cmu_trial(datasets.cmu_dir(), seq)
        positions, names = mocap.forward_kinematics(skel, motion)
        template = skeleton.template_from_asf(skel)
        descriptors = template_graph.template_descriptors(template)
        truth = skeleton.cmu_joints(positions, names)
        for f in np.linspace(0, len(positions) - 1, n_per_sequence + 2)[1:-1].astype(int):
            occupancy, grid = bench_scoop.carved_frame(positions[f], names)
            scooped = scoop_skeleton(occupancy, grid, options.scoop)
            graph = prune_graph(scooped.graph, **vars(options.prune))
            if graph.n_nodes > options.max_nodes:
                continue
            padded = graph.to_padded(pipeline.padded_size(graph.n_nodes, options.max_nodes))
            labels = match.label_graph(padded, descriptors, options.match, root_fill=scooped.root_fill)
            if labels.status != "ok":
                continue
            chest = rules.labels_chest_axis(graph, labels, grid)
            labelled, mask, init = pipeline.fit_inputs(padded, labels, template, shoulder_axis=chest)
            out.append(
                {
                    "name": f"{seq}@{f}",
                    "graph": padded,
                    "template": template,
                    "init": init,
                    "labelled": jnp.asarray(labelled),
                    "mask": jnp.asarray(mask),
                    "left_axis": labels.left_axis.astype(np.float32),
                    "shoulder_axis": chest,
                    "truth": truth[f],
                }
            )
    return out


def run_cmu(quick: bool = False) -> dict:
    """The fit on real pipeline inputs (:func:`cmu_frames`): ms per frame, steps, error."""
    from jaxskel import pipeline

    frames = cmu_frames(1 if quick else 2)
    params = pipeline.PipelineOptions().fit

    def fit_frame(i):
        f = frames[i]
        return fit.fit_skeleton(f["graph"], f["template"], f["init"], f["labelled"], f["mask"], params)

    def init_frame(i):
        f = frames[i]
        return fit_init.init_joints_from_labels(
            f["labelled"],
            f["template"],
            f["graph"],
            f["mask"],
            left_axis=f["left_axis"],
            shoulder_axis=f["shoulder_axis"],
        )

    ms = _frames_ms({"fit": fit_frame, "init": init_frame}, len(frames), 3 if quick else 5)
    results = [fit_frame(i) for i in range(len(frames))]
    errors = np.concatenate(
        [np.linalg.norm(np.asarray(r.joints) - f["truth"], axis=1) for r, f in zip(results, frames, strict=True)]
    )
    return {
        "ms": ms["fit"],
        "init_ms": ms["init"],
        "n_steps": float(np.median([int(r.n_steps) for r in results])),
        "not_successful": int(sum(int(r.result) != 0 for r in results)),
        "median_error_mm": 1e3 * float(np.median(errors)),
        "frames": len(frames),
        "graph_nodes_median": float(np.median([int(np.sum(f["graph"].mask)) for f in frames])),
        "padded_sizes": sorted({int(f["graph"].positions.shape[0]) for f in frames}),
    }


def run(quick: bool = False, source: str = "synthetic") -> dict:
    n_frames = 8 if quick else 16
    reps = 3 if quick else 4
    template, poses, graphs, labelled, inits = make_frames(n_frames)
    lengths = jnp.asarray(template.bone_lengths, jnp.float32)
    mask = jnp.ones(7, bool)

    variants = {"levenberg_marquardt": fit.FitParams()}
    if not quick:
        variants.update(
            {
                "levenberg_marquardt_qr": fit.FitParams(linear_solver="qr"),
                "gauss_newton": fit.FitParams(solver="gauss_newton"),
                "dogleg": fit.FitParams(solver="dogleg"),
                "levenberg_marquardt_no_branches": fit.FitParams(branches=False),
                "levenberg_marquardt_k5": fit.FitParams(samples_per_bone=5),
            }
        )
    fns: dict[str, Callable[..., Any]] = {
        "jaxskel": lambda i: fit.fit_skeleton(graphs[i], template, inits[i], labelled[i]),
        "init": lambda i: fit_init.init_joints_from_labels(labelled[i], template, graphs[i]),
    }
    for name, prm in variants.items():
        fns[name] = lambda i, prm=prm: fit.fit_joints(graphs[i], lengths, inits[i], labelled[i], mask, prm)
    scipy_lm = _scipy_peer(template, graphs, labelled, inits, n_frames)
    fns["scipy_lm"] = lambda i: scipy_lm(i)[0]
    frame_ms = _frames_ms(fns, n_frames, reps)

    stacked = jax.tree.map(lambda *x: jnp.stack(x), *graphs)
    inits_b, labelled_b = jnp.stack(inits), jnp.stack(labelled)
    batch_ms = _interleaved_ms(
        {
            "vmap": lambda: fit.fit_batch(stacked, template, inits_b, labelled_b, vectorize=True),
            "map": lambda: fit.fit_batch(stacked, template, inits_b, labelled_b),
        },
        reps,
    )

    solvers = {}
    for name, prm in variants.items():
        res = [fit.fit_joints(g, lengths, i, lab, mask, prm) for g, i, lab in zip(graphs, inits, labelled, strict=True)]
        solvers[name] = {"ms": frame_ms[name], **_accuracy(res, poses)}
    acc = _accuracy(
        [fit.fit_skeleton(g, template, i, lab) for g, i, lab in zip(graphs, inits, labelled, strict=True)], poses
    )
    out = {
        "jaxskel_ms": frame_ms["jaxskel"],
        "batched_ms": batch_ms["vmap"] / n_frames,
        "mapped_ms": batch_ms["map"] / n_frames,
        "init_ms": frame_ms["init"],
        "solver": "levenberg_marquardt (optimistix, Cholesky normal equations)",
        "n_steps": acc["n_steps"],
        "median_error_mm": acc["median_error_mm"],
        "failed_frames": acc["failed_frames"],
        "frames": n_frames,
        "graph_nodes": int(graphs[0].positions.shape[0]),
        "noise_mm": 1e3 * NOISE_M,
        "solvers": solvers,
        "device": jax.devices()[0].device_kind,
    }
    out["scipy_lm_ms"] = frame_ms["scipy_lm"]
    out["scipy_lm"] = {
        "ms": frame_ms["scipy_lm"],
        **scipy_tolerances(fit.FitParams()),
        **_scipy_accuracy(scipy_lm, poses, n_frames, fit.FitParams().samples_per_bone),
    }
    if source == "cmu":
        out["cmu"] = run_cmu(quick)
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames, default solver only")
    parser.add_argument(
        "--source",
        choices=("synthetic", "cmu"),
        default="synthetic",
        help="cmu: also time the fit on real pipeline inputs (needs the CMU data)",
    )
    parser.add_argument("--out", type=Path, help="write the JSON entry here")
    args = parser.parse_args(argv)
    result = run(quick=args.quick, source=args.source)
    print(f"{'':34s}{'ms/frame':>10s}{'steps':>8s}{'failed':>8s}{'median mm':>11s}")
    for name, r in result["solvers"].items():
        print(f"{name:34s}{r['ms']:10.3f}{r['n_steps']:8.1f}{r['failed_frames']:8d}{r['median_error_mm']:11.2f}")
    for key in ("jaxskel_ms", "batched_ms", "mapped_ms", "init_ms", "scipy_lm_ms"):
        if key in result:
            print(f"{key:34s}{result[key]:10.3f}")
    if "cmu" in result:
        c = result["cmu"]
        print(
            f"{'cmu (real pipeline inputs)':34s}{c['ms']:10.3f}{c['n_steps']:8.1f}{c['not_successful']:8d}"
            f"{c['median_error_mm']:11.2f}   init {c['init_ms']:.3f} ms, {c['frames']} frames"
        )
    if args.out:
        args.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
