"""Estimate a subject's bone lengths from a handful of frames, starting from a wrong template.

Not in the paper (it assumes a template with "approximately the same bone lengths as the user");
this shows what the differentiable fit allows. Each frame's skeleton is fitted to its skeletal
graph with the current bone lengths (:func:`jaxskel.fit.fit_joints`); the outer loss is the mean,
over the frames, of the fit's final residual loss (bones off the graph, end joints off their
labelled nodes), a loss on the fitted joints. Its gradient with respect to the 14 bone lengths goes
through the solves by optimistix's implicit adjoint, and plain gradient descent (Adam steps on the
log-lengths) moves the lengths. The bones are then re-fitted with the new lengths, and so on.

The frames are graphs sampled from known poses of a subject whose lengths we know, so the error
before and after can be measured. Run ``python experiments/bone_lengths.py`` (about a minute on
a 2-core CPU, most of it compilation).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jaxskel import fit, fit_init  # noqa: E402
from jaxskel.skeleton import BONES, JOINTS, Template, random_pose, symmetric_template  # noqa: E402

SUBJECT_LEFT = {  # metres, z up: a 1.78 m adult
    "Head": (0.0, 0.0, 1.78),
    "Neck": (0.0, 0.0, 1.52),
    "Pelvis": (0.0, 0.0, 1.01),
    "ShoulderL": (0.19, 0.0, 1.48),
    "ElbowL": (0.23, 0.0, 1.18),
    "HandL": (0.26, 0.0, 0.91),
    "HipL": (0.10, 0.0, 0.96),
    "KneeL": (0.10, 0.02, 0.52),
    "FootL": (0.10, 0.0, 0.08),
}


def subject_template() -> Template:
    return symmetric_template(SUBJECT_LEFT, name="subject")


def subject_pose(rng, template: Template) -> np.ndarray:
    """A pose with the template's lengths: limbs turned 0.3-1 rad, torso 0.05-0.3 rad, not moved."""
    return random_pose(rng, template, limb_angle=(0.3, 1.0), torso_angle=(0.05, 0.3), floor_shift=0.0)


def run(
    n_frames: int = 6,
    iterations: int = 150,
    error: float = 0.12,
    noise: float = 0.005,
    seed: int = 0,
    verbose: bool = True,
) -> dict:
    """Estimate the bone lengths; returns the true, initial and estimated lengths (m) and errors."""
    rng = np.random.default_rng(seed)
    subject = subject_template()
    true = subject.bone_lengths
    # The wrong template: every bone 10-15 % too long or too short (``error`` is the mean).
    wrong = true * (1.0 + rng.choice([-1.0, 1.0], len(BONES)) * rng.uniform(error - 0.02, error + 0.03, len(BONES)))
    poses = [subject_pose(rng, subject) for _ in range(n_frames)]
    synthetic = [fit.sample_graph_from_joints(p, noise=noise, seed=seed * 100 + i) for i, p in enumerate(poses)]
    graphs = jax.tree.map(lambda *x: jnp.stack(x), *[s.graph for s in synthetic])
    labelled = jnp.stack([jnp.asarray(s.labelled) for s in synthetic])
    mask = jnp.ones((n_frames, 7), bool)
    params = fit.FitParams(rtol=1e-5, atol=1e-6)

    def frame_loss(lengths, frame):
        graph, lab, m = frame
        # The initialisation uses the current lengths but is not differentiated: the implicit
        # adjoint gives the fitted pose's dependence on the lengths whatever the start.
        init = jax.lax.stop_gradient(fit_init.init_joints_from_labels(lab, subject, graph, m, bone_lengths=lengths))
        res = fit.fit_joints(graph, lengths, init, lab, m, params)
        return res.loss, res

    @jax.jit
    def loss_and_grad(log_lengths):
        def total(ll):
            losses, res = jax.lax.map(lambda fr: frame_loss(jnp.exp(ll), fr), (graphs, labelled, mask))
            return jnp.mean(losses), res

        (value, res), grad = jax.value_and_grad(total, has_aux=True)(log_lengths)
        return value, grad, res

    # Adam on the log-lengths: scale-free steps (each bone moves by about ``lr`` of its length).
    lr, beta1, beta2 = 0.01, 0.9, 0.999
    theta = jnp.log(jnp.asarray(wrong, jnp.float32))
    m1 = jnp.zeros_like(theta)
    m2 = jnp.zeros_like(theta)
    start = time.perf_counter()
    history = []
    for it in range(1, iterations + 1):
        value, grad, res = loss_and_grad(theta)
        m1 = beta1 * m1 + (1 - beta1) * grad
        m2 = beta2 * m2 + (1 - beta2) * grad**2
        step = lr * (m1 / (1 - beta1**it)) / (jnp.sqrt(m2 / (1 - beta2**it)) + 1e-12)
        theta = theta - step * (0.99**it)  # a slowly shrinking step settles the last millimetres
        history.append(float(value))
        if verbose and (it == 1 or it % 25 == 0):
            err = np.abs(np.exp(np.asarray(theta)) - true)
            print(
                f"  iteration {it:4d}  loss {float(value):.3e}  mean |error| {1e3 * err.mean():6.1f} mm"
                f"  fits successful {int(np.sum(np.asarray(res.result) == 0))}/{n_frames}"
            )
    estimate = np.exp(np.asarray(theta, np.float64))
    before = np.abs(wrong - true)
    after = np.abs(estimate - true)
    return {
        "true": true,
        "initial": wrong,
        "estimate": estimate,
        "mean_error_before_mm": 1e3 * before.mean(),
        "max_error_before_mm": 1e3 * before.max(),
        "mean_error_after_mm": 1e3 * after.mean(),
        "max_error_after_mm": 1e3 * after.max(),
        "mean_relative_before": float(np.mean(before / true)),
        "mean_relative_after": float(np.mean(after / true)),
        "loss_history": history,
        "seconds": time.perf_counter() - start,
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=6, help="number of frames (default 6)")
    parser.add_argument("--iterations", type=int, default=150, help="gradient steps (default 150)")
    parser.add_argument("--error", type=float, default=0.12, help="mean relative error of the wrong template (0.12)")
    parser.add_argument("--noise", type=float, default=0.005, help="graph node jitter, m (0.005)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    print(f"Estimating 14 bone lengths from {args.frames} frames, template {100 * args.error:.0f}% off on average")
    out = run(args.frames, args.iterations, args.error, args.noise, args.seed)
    print(f"\n{'bone':22s}{'true mm':>9s}{'start mm':>10s}{'estimate mm':>13s}{'error mm':>10s}")
    for b, (p, c) in enumerate(BONES):
        print(
            f"{JOINTS[p] + '-' + JOINTS[c]:22s}{1e3 * out['true'][b]:9.1f}{1e3 * out['initial'][b]:10.1f}"
            f"{1e3 * out['estimate'][b]:13.1f}{1e3 * (out['estimate'][b] - out['true'][b]):10.1f}"
        )
    print(
        f"\nmean |error| before {out['mean_error_before_mm']:.1f} mm ({100 * out['mean_relative_before']:.1f} %), "
        f"after {out['mean_error_after_mm']:.1f} mm ({100 * out['mean_relative_after']:.1f} %); "
        f"max before {out['max_error_before_mm']:.1f} mm, after {out['max_error_after_mm']:.1f} mm "
        f"({out['seconds']:.1f} s)"
    )


if __name__ == "__main__":
    main()
