"""Benchmark of the skeleton fit (fit.py): time per frame after compilation, steps, accuracy.

Input: graphs sampled every 3 cm along known poses of a hand-made adult template (1 cm jitter on
every node), padded to 256 nodes, labels at the graph's nodes for the seven labelled joints,
initialisation from the labels with the graph (:func:`jaxskel.fit.init_joints_from_labels`).

Measured in one process on the same frames (medians over frames and repeats; the CPU is shared, so
medians, never means):

- ``jaxskel_ms``: :func:`jaxskel.fit.fit_skeleton`, one frame per call (the public entry point).
- ``batched_ms``: per frame, ``fit_batch(..., vectorize=True)`` (``vmap``); ``mapped_ms``: per frame,
  ``fit_batch`` (``lax.map``, the default).
- ``init_ms``: :func:`jaxskel.fit.init_joints_from_labels` with the graph.
- ``solvers``: each optimistix solver (Levenberg-Marquardt with Cholesky normal equations or QR,
  Gauss-Newton, dogleg): ms per frame, median steps, frames with a joint more than 5 cm off, median error.
- ``scipy_lm_ms``: peer, SciPy's MINPACK Levenberg-Marquardt (``least_squares(method="lm")``) on the
  same residuals (jitted JAX residual and Jacobian called from SciPy).

Run ``python benchmarks/bench_fit.py [--quick] [--out FILE]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jaxskel import fit  # noqa: E402
from jaxskel.skeleton import Template, random_pose, symmetric_template  # noqa: E402

# A frame counts as failed when a joint is farther than this from the truth: with 1 cm of jitter on
# the graph's nodes the fitted joints are off by ~1 cm (median) and up to ~3 cm, so this flags wrong
# local minima (a limb on the wrong branch, a flipped torso), not the noise.
POSE_FAIL_M = 0.05
NOISE_M = 0.01


def adult_template() -> Template:
    return symmetric_template({
        "Head": (0.0, 0.0, 1.75), "Neck": (0.0, 0.0, 1.50), "Pelvis": (0.0, 0.0, 1.00),
        "ShoulderL": (0.18, 0.0, 1.47), "ElbowL": (0.22, 0.0, 1.18), "HandL": (0.25, 0.0, 0.92),
        "HipL": (0.10, 0.0, 0.95), "KneeL": (0.10, 0.02, 0.52), "FootL": (0.10, 0.0, 0.08)}, name="adult")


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
    inits = [fit.init_joints_from_labels(lab, template, g) for lab, g in zip(labelled, graphs)]
    return template, poses, graphs, labelled, inits


def _interleaved_ms(calls: dict, reps: int) -> dict:
    """Median ms of each zero-argument callable, measured round robin (the CPU is shared with other
    work whose load drifts: interleaving gives every variant the same conditions)."""
    for fn in calls.values():
        jax.block_until_ready(fn())  # compile / warm up
    times = {name: [] for name in calls}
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
    errors = [np.linalg.norm(np.asarray(r.joints) - p, axis=1) for r, p in zip(results, poses)]
    return {
        "median_error_mm": 1e3 * float(np.median(np.concatenate(errors))),
        "failed_frames": int(sum(e.max() > POSE_FAIL_M for e in errors)),
        "n_steps": float(np.median([int(r.n_steps) for r in results])),
        "not_successful": int(sum(int(r.result) != 0 for r in results)),
    }


def _scipy_peer(template, graphs, labelled, inits, n_frames: int):
    """SciPy's MINPACK LM on the same residuals (jitted residual and Jacobian, fixed candidates):
    returns ``fn(i)`` solving frame i."""
    from scipy.optimize import least_squares

    params = fit.FitParams()
    lengths = jnp.asarray(template.bone_lengths, jnp.float32)
    prepare = jax.jit(lambda g, i, lab: fit._prepare_args(g, lengths, i, lab, jnp.ones(7, bool), params))
    k = params.samples_per_bone
    res_fn = jax.jit(lambda y, a: jnp.concatenate(fit._residual_parts(y, a, k)[2]))
    jac_fn = jax.jit(jax.jacfwd(lambda y, a: jnp.concatenate(fit._residual_parts(y, a, k)[2])))
    setups = [prepare(g, i, lab) for g, i, lab in zip(graphs[:n_frames], inits, labelled)]

    def solve(i):
        args, y0 = setups[i]
        out = least_squares(lambda y: np.asarray(res_fn(y.astype(np.float32), args), np.float64),
                            np.asarray(y0, np.float64), method="lm",
                            jac=lambda y: np.asarray(jac_fn(y.astype(np.float32), args), np.float64),
                            xtol=1e-4, ftol=1e-8)
        return jnp.asarray(out.x)

    return solve


def run(quick: bool = False) -> dict:
    n_frames = 8 if quick else 16
    reps = 3 if quick else 4
    template, poses, graphs, labelled, inits = make_frames(n_frames)
    lengths = jnp.asarray(template.bone_lengths, jnp.float32)
    mask = jnp.ones(7, bool)

    variants = {"levenberg_marquardt": fit.FitParams()}
    if not quick:
        variants.update({
            "levenberg_marquardt_qr": fit.FitParams(linear_solver="qr"),
            "gauss_newton": fit.FitParams(solver="gauss_newton"),
            "dogleg": fit.FitParams(solver="dogleg"),
            "levenberg_marquardt_no_branches": fit.FitParams(branches=False),
            "levenberg_marquardt_k3": fit.FitParams(samples_per_bone=3),
        })
    fns = {
        "jaxskel": lambda i: fit.fit_skeleton(graphs[i], template, inits[i], labelled[i]),
        "init": lambda i: fit.init_joints_from_labels(labelled[i], template, graphs[i]),
    }
    for name, prm in variants.items():
        fns[name] = lambda i, prm=prm: fit.fit_joints(graphs[i], lengths, inits[i], labelled[i], mask, prm)
    if not quick:
        fns["scipy_lm"] = _scipy_peer(template, graphs, labelled, inits, n_frames)
    frame_ms = _frames_ms(fns, n_frames, reps)

    stacked = jax.tree.map(lambda *x: jnp.stack(x), *graphs)
    inits_b, labelled_b = jnp.stack(inits), jnp.stack(labelled)
    batch_ms = _interleaved_ms({
        "vmap": lambda: fit.fit_batch(stacked, template, inits_b, labelled_b, vectorize=True),
        "map": lambda: fit.fit_batch(stacked, template, inits_b, labelled_b),
    }, reps)

    solvers = {}
    for name, prm in variants.items():
        res = [fit.fit_joints(g, lengths, i, lab, mask, prm) for g, i, lab in zip(graphs, inits, labelled)]
        solvers[name] = {"ms": frame_ms[name], **_accuracy(res, poses)}
    acc = _accuracy([fit.fit_skeleton(g, template, i, lab) for g, i, lab in zip(graphs, inits, labelled)], poses)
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
    if "scipy_lm" in frame_ms:
        out["scipy_lm_ms"] = frame_ms["scipy_lm"]
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames, default solver only")
    parser.add_argument("--out", type=Path, help="write the JSON entry here")
    args = parser.parse_args(argv)
    result = run(quick=args.quick)
    print(f"{'':34s}{'ms/frame':>10s}{'steps':>8s}{'failed':>8s}{'median mm':>11s}")
    for name, r in result["solvers"].items():
        print(f"{name:34s}{r['ms']:10.3f}{r['n_steps']:8.1f}{r['failed_frames']:8d}{r['median_error_mm']:11.2f}")
    for key in ("jaxskel_ms", "batched_ms", "mapped_ms", "init_ms", "scipy_lm_ms"):
        if key in result:
            print(f"{key:34s}{result[key]:10.3f}")
    if args.out:
        args.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
