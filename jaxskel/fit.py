"""Skeleton refinement (paper §3.3): fit the template skeleton to the skeletal graph.

The paper initialises its skeleton model from the seven labelled graph nodes (head, hands, feet,
neck, pelvis; :mod:`jaxskel.fit_init`) and then refines the joints "until it fits to the graph"
while the bones keep the template's lengths, attracting the bones to the skeletal graph (instead of
to the medial surface as in its reference [3]). Here that refinement is a nonlinear least-squares
problem solved with optimistix's Levenberg-Marquardt:

* Parameters: the pelvis position and two numbers ``(a_b, c_b)`` per bone (31 in all), the bone's
  direction in a chart around its initial direction ``u_b``: ``w_b = a_b t_b + c_b s_b`` with
  ``t_b, s_b`` perpendicular to ``u_b``, and ``d_b = cos|w_b| u_b + sin|w_b| w_b / |w_b|`` (the
  exponential map: every direction up to half a turn from the start, smooth). Joints follow
  by forward kinematics, ``child = parent + length_b * d_b``, so every bone has exactly the
  template's length whatever the solver does, with no gauge residual and small normal equations
  (31 x 31) per step.
* Bone residuals: each bone is sampled at ``samples_per_bone`` interior points, and each sample is
  attracted to the nearest edge of the skeletal graph (the 3-vector from the closest point of that
  edge). The nearest edge is chosen inside the residual, among the ``candidates_per_bone`` edges
  nearest to the bone in the initial pose; the choice carries no gradient, the distance to the
  chosen edge does (the gradient of a min, right almost everywhere).
* Label residuals: the end joints (Head, HandL, HandR, FootL, FootR) are attracted to their
  labelled nodes, Neck and Pelvis more weakly (eq. 6 places them only roughly).
* Robustness: every residual vector passes through a Huber weight (``huber_delta``): plain least
  squares within ``huber_delta`` of its target, a pull that grows only linearly beyond, so a
  spurious branch or a wrong label cannot drag the skeleton far.

Additions beyond the paper, each switched off by one :class:`FitParams` value:

* ``branches=False``: every edge attracts every bone; on (default), each bone looks only at its
  own branch of the graph, the tree path between the labelled nodes it belongs between.
* ``free_arm_length=0``: the arms are drawn to their whole branch; above 0, an arm is drawn only to
  its branch off the trunk, and only where that part is about as long as the arm: an arm hanging
  against the torso has no branch of its own in the hull's graph.
* ``elbow_hold_weight=0``: no pull of such an arm's elbow towards its initial position.
* ``girdle_prior_weight=0``: no pull of the shoulders and hips towards their initial offsets.

Shapes are fixed (15 joints, 14 bones, ``M`` padded graph nodes) and every float (weights, bone
lengths, tolerances, the graph, the labels) is traced, so a whole sequence compiles once;
:func:`fit_joints` can be ``vmap``-ed and differentiated (optimistix's implicit adjoint) with
respect to the bone lengths, the graph's node positions and the labels. Failures never raise: the
optimistix result code is kept per frame.

Static (recompiles when changed): ``M``, ``samples_per_bone``, ``candidates_per_bone``,
``branches``, ``max_steps``, ``solver``, ``linear_solver``. Traced: everything else.
"""

from __future__ import annotations

import functools
from typing import NamedTuple, cast

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, ArrayLike, Bool, Float, Int, Real

from jaxskel.errors import InputError, describe_array
from jaxskel.fit_common import (
    ARM_BONES,
    ARM_OF_BONE,
    BONE_CHILD,
    BONE_PARENT,
    ELBOW_BONES,
    ELBOWS,
    LABEL_JOINT,
    N_BONES,
    N_JOINTS,
    N_LABELS,
    PELVIS,
    TRUNK,
    argmin_last,
    bone_lengths_of,
    check_array,
    check_graph,
    dot3,
    edge_lengths,
    graph_segments,
    init_inputs,
    label_paths,
    mask_or_default,
    norm3,
    template_lengths,
)
from jaxskel.fit_init import InitParams, init_one
from jaxskel.graph import PaddedGraph
from jaxskel.skeleton import BONES, JOINT_INDEX, JOINTS, LABELLED_JOINTS, Template

_IS_END_LABEL = np.array([j not in ("Neck", "Pelvis") for j in LABELLED_JOINTS])
# Bones of the shoulder and hip girdles: in a real skeletal graph the torso is one chain and these
# short sideways bones lie off it, so they are attracted more weakly.
_IS_GIRDLE = np.array([JOINTS[c].startswith(("Shoulder", "Hip")) for _, c in BONES])


def _ancestor_matrix() -> np.ndarray:
    """A[j, b] = 1 when bone b lies on the path from the pelvis to joint j (FK as one matmul)."""
    a = np.zeros((N_JOINTS, N_BONES), dtype=np.float32)
    bone_of_child = {c: b for b, (_, c) in enumerate(BONES)}
    for j in range(N_JOINTS):
        k = j
        while k != PELVIS:
            b = bone_of_child[k]
            a[j, b] = 1.0
            k = BONES[b][0]
    return a


_ANCESTORS = _ancestor_matrix()

SOLVERS = ("levenberg_marquardt", "gauss_newton", "dogleg")


class FitParams(eqx.Module):
    """Weights and solver settings of the skeleton fit.

    Float fields are traced (sweeping them does not recompile); fields marked static are part of
    the compiled program. Weights are relative: each residual is a distance in m times its weight.
    """

    bone_weight: Real[ArrayLike, ""] = 1.0
    """Pull of each bone sample towards the nearest graph edge. Usual 0.5-2."""
    girdle_weight: Real[ArrayLike, ""] = 0.5
    """The same for the four shoulder and hip bones, which in a real graph lie beside the torso
    chain rather than on it. Usual 0-1."""
    end_weight: Real[ArrayLike, ""] = 2.0
    """Pull of Head, HandL, HandR, FootL, FootR towards their labelled nodes. Usual 1-5."""
    inner_weight: Real[ArrayLike, ""] = 0.3
    """Pull of Neck and Pelvis towards their labelled nodes: weak, since eq. 6 places them only
    roughly. Usual 0.1-1."""
    huber_delta: Real[ArrayLike, ""] = 0.05
    """Residual distance (m) beyond which a pull grows linearly, not quadratically, so that a
    spurious branch or a wrong label cannot drag the skeleton far. Usual 0.02-0.1."""
    girdle_prior_weight: Real[ArrayLike, ""] = 1.0
    """Pull of the shoulders (from the neck) and hips (from the pelvis) towards their offsets in
    the initial pose, an addition beyond the paper. Where the arms hang against the torso the
    scooped graph has no upper arms, and without it the upper arms, drawn to the nearest edges,
    fold the shoulders across the chest. It biases the girdle towards the initialisation: 0
    switches it off, for graphs that do show the upper arms. Usual 0.3-3."""
    free_arm_length: Real[ArrayLike, ""] = 0.85
    """With ``branches``, an addition beyond the paper: the upper arm and forearm are drawn to
    their branch less the trunk (the graph path head -> pelvis), and only where that part is at
    least this many times the arm's length (upper arm + forearm). A free arm's branch leaves the
    trunk at the shoulder and is longer than the arm; an arm hanging by the torso merges with it
    in the hull, and its branch leaves the trunk near the hand, a stub that would fold the arm onto
    the spine. 0 switches it off: every bone drawn to its whole branch. Usual 0.7-0.9."""
    elbow_hold_weight: Real[ArrayLike, ""] = 0.3
    """Pull (a multiple of ``bone_weight``) of the elbow of an arm drawn to no edge towards its
    initial position (where the initialisation hangs it), an addition beyond the paper: without
    it the elbow's turn about the shoulder-hand axis is a flat direction of the loss and the solve
    may run out of steps. 0 switches it off. Usual 0.1-1."""
    rtol: Real[ArrayLike, ""] = 3e-2
    """optimistix's relative termination tolerance on the parameters. On real graphs Gauss-Newton
    converges only linearly (large residuals remain: arms without graph edges, the girdle prior),
    and the last steps creep along flat directions that do not bring the joints closer to the
    truth: a loose tolerance stops there. Usual 1e-6 (tight) to 3e-2."""
    atol: Real[ArrayLike, ""] = 3e-3
    """optimistix's absolute termination tolerance (m), as ``rtol``. Usual 1e-7 to 3e-3."""
    samples_per_bone: int = eqx.field(static=True, default=3)
    """Sample points per bone, at ``(k + 0.5) / K`` of its length. Few samples near a bone's ends
    pull it less towards the torso's edges where the graph has no upper arm. Usual 3-5."""
    candidates_per_bone: int = eqx.field(static=True, default=32)
    """Graph edges nearest to each bone of the initial pose among which its samples look for
    their nearest edge (at most ``M``). Usual 16-64."""
    branches: bool = eqx.field(static=True, default=True)
    """Attract each bone only to its branch of the graph, an addition beyond the paper: the tree
    path between the labelled nodes it belongs between (arm and shoulder bones: head to hand; leg
    and hip bones: pelvis to foot; spine and neck: head to pelvis), so that an arm lying against
    the torso is not pulled onto it. False switches it off: every edge attracts every bone."""
    max_steps: int = eqx.field(static=True, default=50)
    """Step budget; running out gives ``nonlinear_max_steps_reached``. Usual 20-100."""
    solver: str = eqx.field(static=True, default="levenberg_marquardt")
    """One of :data:`SOLVERS`."""
    linear_solver: str = eqx.field(static=True, default="cholesky")
    """``"cholesky"`` (the normal equations, cheapest per step on CPU) or ``"qr"``."""

    def __check_init__(self):
        if self.solver not in SOLVERS:
            raise InputError(f"FitParams.solver: expected one of {SOLVERS}, got {self.solver!r}")
        if self.linear_solver not in ("cholesky", "qr"):
            raise InputError(f"FitParams.linear_solver: expected 'cholesky' or 'qr', got {self.linear_solver!r}")
        if int(self.samples_per_bone) < 1 or int(self.max_steps) < 1:
            raise InputError(
                f"FitParams: samples_per_bone and max_steps must be >= 1, got "
                f"{self.samples_per_bone} and {self.max_steps}"
            )


class FitResult(NamedTuple):
    """The fitted skeleton of one frame (or, from :func:`fit_batch`, of each frame: leading ``F``).

    - ``joints`` (15, 3) m, in :data:`~jaxskel.skeleton.JOINTS` order.
    - ``result``: optimistix result code (``int32``); 0 = successful, see :func:`result_message`.
    - ``n_steps``: solver steps taken.
    - ``loss``: final ``0.5 * sum(residual**2)`` (m², weighted).
    - ``graph_rms``: root mean square distance of the bone samples to the graph, m.
    """

    joints: Float[Array, "*F J 3"]
    result: Int[Array, "*F"]
    n_steps: Int[Array, "*F"]
    loss: Float[Array, "*F"]
    graph_rms: Float[Array, "*F"]


def result_message(code: int) -> str:
    """Human-readable meaning of a :attr:`FitResult.result` code ('' for success)."""
    return optx.RESULTS._index_to_message[int(code)]


# --------------------------------------------------------------------------------------------
# Geometry


def _segment_d2(points, a, b):
    """Squared distances (P, E) from points (P,3) to segments (E,3)-(E,3).

    Written coordinate by coordinate on (P, E) planes: XLA's CPU code for a trailing axis of 3 is
    several times slower than for these broadcasts.
    """
    ab = b - a
    inv = 1.0 / jnp.maximum(dot3(ab, ab), 1e-12)
    d = [points[:, k][:, None] - a[:, k][None, :] for k in range(3)]
    u = [ab[:, k][None, :] for k in range(3)]
    t = jnp.clip((d[0] * u[0] + d[1] * u[1] + d[2] * u[2]) * inv[None, :], 0.0, 1.0)
    e = [d[k] - t * u[k] for k in range(3)]
    return e[0] * e[0] + e[1] * e[1] + e[2] * e[2]


def _candidate_edges(joints, seg_a, allowed, n_candidates: int):
    """For each bone of ``joints``, the ``n_candidates`` allowed graph edges nearest to it (B, C)
    and whether each is a real edge. The solve then searches only these: a full search of all
    ``M`` edges at every residual evaluation costs most of the solve's time. Edge i is ranked by
    the distance of its node i to the bone (edges are ~one node spacing long). ``allowed`` (B, M)."""
    joints, seg_a = jax.lax.stop_gradient((joints, seg_a))
    d2 = _segment_d2(seg_a, joints[BONE_PARENT], joints[BONE_CHILD]).T  # (B, M)
    neg, idx = jax.lax.top_k(jnp.where(allowed, -d2, -jnp.inf), n_candidates)
    return idx, jnp.isfinite(neg)


# The labelled nodes between which each bone's branch of the graph runs (a tree has one path
# between two nodes): arms and shoulders on the path head -> hand, legs and hips on pelvis -> foot,
# the spine and neck on head -> pelvis.
def _bone_branches() -> np.ndarray:
    out = []
    for _, c in BONES:
        name = JOINTS[c]
        side = name[-1] if name[-1] in "LR" and name != "Head" else ""
        if name[:-1] in ("Shoulder", "Elbow", "Hand"):
            out.append(("Head", "Hand" + side))
        elif name[:-1] in ("Hip", "Knee", "Foot"):
            out.append(("Pelvis", "Foot" + side))
        else:
            out.append(("Head", "Pelvis"))
    return np.array([[LABELLED_JOINTS.index(a), LABELLED_JOINTS.index(b)] for a, b in out], np.int32)


_BONE_BRANCH = _bone_branches()
# The shoulder and hip joints and the joints they hang from (the girdle prior).
_GIRDLE_JOINT = np.array([JOINT_INDEX[j] for j in ("ShoulderL", "ShoulderR", "HipL", "HipR")], np.int32)
_GIRDLE_ANCHOR = np.array([JOINT_INDEX[j] for j in ("Neck", "Neck", "Pelvis", "Pelvis")], np.int32)


def _branch_edges(graph: PaddedGraph, labels, label_mask, arms_off_trunk=False):
    """(B, M) bool: the edges each bone may be attracted to: those on the graph path between the
    labelled nodes of its branch (:data:`_BONE_BRANCH`; each label snapped to its nearest node).
    Every valid edge when a label is missing or the path is empty. ``arms_off_trunk`` (a bool,
    traced or not): the upper arms' and forearms' paths less the trunk's (head to pelvis), where
    that leaves any edge."""
    mask = jnp.asarray(graph.mask)
    on_path = label_paths(graph, labels)
    a, b = _BONE_BRANCH[:, 0], _BONE_BRANCH[:, 1]
    path = on_path[a] ^ on_path[b]  # edge (i, parent i) is on the path between the two nodes
    trunk = on_path[TRUNK[0]] ^ on_path[TRUNK[1]]
    off = path & ~trunk[None, :] & label_mask[TRUNK[0]] & label_mask[TRUNK[1]]
    use_off = jnp.asarray(ARM_BONES) & jnp.any(off, axis=1) & arms_off_trunk
    path = jnp.where(use_off[:, None], off, path)
    known = label_mask[a] & label_mask[b] & jnp.any(path, axis=1)
    return jnp.where(known[:, None], path, mask[None, :])


def _huber_factor(d2, delta):
    """Factor that scales a residual vector of squared norm ``d2`` to squared norm
    2*huber(|vec|, delta): 1 within ``delta``, then a pull that grows only linearly."""
    far = d2 > delta * delta
    d = jnp.sqrt(jnp.where(far, d2, 1.0))  # safe: never sqrt(0) on the branch that is used
    return jnp.where(far, jnp.sqrt(jnp.maximum(2.0 * delta * d - delta * delta, 0.0)) / d, 1.0)


def _chart(joints):
    """Each bone's initial direction ``u`` and two unit vectors ``t, s`` perpendicular to it and to
    each other, all (3, B) coordinates first, from a pose (15, 3)."""
    v = joints[BONE_CHILD] - joints[BONE_PARENT]
    u = (v / jnp.maximum(norm3(v), 1e-9)[:, None]).T
    # The world axis least aligned with u, made perpendicular to it.
    axis = jnp.argmin(jnp.abs(u), axis=0)
    e = (jnp.arange(3)[:, None] == axis[None, :]).astype(u.dtype)
    t = e - jnp.sum(e * u, axis=0)[None, :] * u
    t = t / jnp.sqrt(jnp.sum(t * t, axis=0))[None, :]
    s = jnp.stack([u[1] * t[2] - u[2] * t[1], u[2] * t[0] - u[0] * t[2], u[0] * t[1] - u[1] * t[0]])
    return u, t, s


def _point_matrix(n_samples: int) -> np.ndarray:
    """Rows map the scaled bone vectors (B,) to points relative to the pelvis: the bone samples
    (B*K rows, bone-major), then the labelled joints (7), then all joints (15)."""
    t = (np.arange(n_samples) + 0.5) / n_samples
    eye = np.eye(N_BONES, dtype=np.float32)
    samples = _ANCESTORS[BONE_PARENT][:, None, :] + t[None, :, None] * eye[:, None, :]
    return np.concatenate([samples.reshape(-1, N_BONES), _ANCESTORS[LABEL_JOINT], _ANCESTORS]).astype(np.float32)


def _points(y, lengths, chart, n_samples: int):
    """(3, B*K + 7 + 15) points of the pose ``y`` = [pelvis (3), a (B), c (B)] in the bones' charts
    (see :func:`_chart`, :func:`_point_matrix`), coordinates first. Everything in the solve is laid
    out coordinates-first: XLA's CPU kernels for a trailing axis of 3 are several times slower."""
    u, t, s = chart
    pelvis, a, c = y[:3], y[3 : 3 + N_BONES], y[3 + N_BONES :]
    # The exponential map: turn u by |w| towards w = a t + c s. Uniform up to half a turn, where
    # normalize(u + w) flattens out near a quarter turn and slows the solve.
    # The series below 1e-8 rad^2 keeps the derivatives finite at w = 0, the starting point.
    w = a[None, :] * t + c[None, :] * s
    angle2 = a * a + c * c
    small = angle2 < 1e-8
    angle = jnp.sqrt(jnp.where(small, 1.0, angle2))
    cos = jnp.where(small, 1.0 - 0.5 * angle2, jnp.cos(angle))
    sinc = jnp.where(small, 1.0 - angle2 / 6.0, jnp.sin(angle) / angle)
    scaled = (u * cos[None, :] + w * sinc[None, :]) * lengths[None, :]
    return scaled @ jnp.asarray(_point_matrix(n_samples)).T + pelvis[:, None]


# --------------------------------------------------------------------------------------------
# Residuals and solve


class _Args(NamedTuple):
    cand_a: Array  # (3, B, C) start of each bone's candidate edges
    cand_ab: Array  # (3, B, C) edge vectors
    cand_inv: Array  # (B, C) 1 / squared edge length
    cand_valid: Array  # (B, C)
    lengths: Array  # (B,)
    labels: Array  # (3, 7)
    label_w: Array  # (7,)
    bone_w: Array  # (B,)
    huber_delta: Array
    chart: tuple  # (u, t, s), each (3, B): the bones' initial directions and their tangent planes
    girdle_offsets: Array  # (4, 3) initial offsets of the girdle joints from their anchors
    girdle_weight: Array
    elbow_hold: Array  # (2, 3) the initial elbows
    elbow_w: Array  # (2,) their pull: on an arm that is drawn to no edge, else 0


def _bone_residual_plain(samples, cand_a, cand_ab, cand_inv, cand_valid, bone_w, delta):
    """Weighted, Huber-scaled vectors (3, B, K) from the nearest candidate edge to each bone sample
    (3, B, K), and the unweighted vectors."""
    # The choice of edge carries no gradient; the distance to the chosen edge does.
    s = jax.lax.stop_gradient(samples)
    d = s[:, :, :, None] - cand_a[:, :, None, :]  # (3, B, K, C)
    ab = cand_ab[:, :, None, :]
    t = jnp.clip((d[0] * ab[0] + d[1] * ab[1] + d[2] * ab[2]) * cand_inv[:, None, :], 0.0, 1.0)
    e = d - t[None] * ab
    d2 = jnp.where(cand_valid[:, None, :], e[0] * e[0] + e[1] * e[1] + e[2] * e[2], jnp.inf)
    idx = argmin_last(d2)  # (B, K)

    def pick(x):  # (..., B, C) -> (..., B, K)
        return jnp.take_along_axis(x, jnp.broadcast_to(idx, x.shape[:-1] + idx.shape[-1:]), axis=-1)

    a, ab, inv = pick(cand_a), pick(cand_ab), pick(cand_inv)
    d = samples - a
    t = jnp.clip((d[0] * ab[0] + d[1] * ab[1] + d[2] * ab[2]) * inv, 0.0, 1.0)
    vec = d - t[None] * ab
    f = _huber_factor(vec[0] ** 2 + vec[1] ** 2 + vec[2] ** 2, delta)
    return vec * (f * bone_w[:, None])[None], vec


@jax.custom_jvp
def _bone_residual(samples, cand_a, cand_ab, cand_inv, cand_valid, bone_w, delta):
    return _bone_residual_plain(samples, cand_a, cand_ab, cand_inv, cand_valid, bone_w, delta)


@functools.partial(_bone_residual.defjvp, symbolic_zeros=True)
def _bone_residual_jvp(primals, tangents):
    # Each sample's residual depends on that sample alone, so its 3x3 Jacobian comes from three
    # directional derivatives (all samples at once), and the solver's 31-column Jacobian is then a
    # cheap contraction. Differentiating the residual end to end instead made XLA re-evaluate the
    # projection and Huber terms for every column: the largest kernel of the solve.
    samples, *rest = primals
    ds, *drest = tangents

    def of_samples(x):
        return _bone_residual_plain(x, *rest)

    out, lin = jax.linearize(of_samples, samples)
    basis = jnp.broadcast_to(jnp.eye(3, dtype=samples.dtype)[:, :, None, None], (3,) + samples.shape)
    per_sample = jax.vmap(lin)(basis)  # [j][0]: d residual / d sample_j, each (3, B, K)
    zero = jax.tree.map(jnp.zeros_like, out)
    tangent = zero
    if not isinstance(ds, SymbolicZero):
        tangent = jax.tree.map(lambda m: m[0] * ds[0][None] + m[1] * ds[1][None] + m[2] * ds[2][None], per_sample)
    if not all(isinstance(t, SymbolicZero) for t in drest):

        def of_rest(*r):
            return _bone_residual_plain(samples, *r)

        drest = [jnp.zeros_like(p) if isinstance(t, SymbolicZero) else t for p, t in zip(rest, drest)]
        drest = [
            t if jnp.issubdtype(p.dtype, jnp.inexact) else np.zeros(p.shape, jax.dtypes.float0)
            for p, t in zip(rest, drest)
        ]
        _, extra = jax.jvp(of_rest, tuple(rest), tuple(drest))
        tangent = jax.tree.map(jnp.add, tangent, extra)
    return out, tangent


def _residual_parts(y, args: _Args, n_samples: int):
    pts = _points(y, args.lengths, args.chart, n_samples)
    n_bone = N_BONES * n_samples
    samples = pts[:, :n_bone].reshape(3, N_BONES, n_samples)
    bone_res, bone_vec = _bone_residual(
        samples, args.cand_a, args.cand_ab, args.cand_inv, args.cand_valid, args.bone_w, args.huber_delta
    )
    label_vec = pts[:, n_bone : n_bone + N_LABELS] - args.labels
    g = _huber_factor(label_vec[0] ** 2 + label_vec[1] ** 2 + label_vec[2] ** 2, args.huber_delta)
    label_res = label_vec * (g * args.label_w)[None]
    joints = pts[:, n_bone + N_LABELS :].T
    girdle_res = args.girdle_weight * (joints[_GIRDLE_JOINT] - joints[_GIRDLE_ANCHOR] - args.girdle_offsets)
    elbow_res = args.elbow_w[:, None] * (joints[ELBOWS] - args.elbow_hold)
    return (
        joints,
        bone_vec,
        (bone_res.reshape(-1), label_res.reshape(-1), girdle_res.reshape(-1), elbow_res.reshape(-1)),
    )


def _make_solver(params: FitParams):
    # Tolerances may be traced values: optimistix only does arithmetic with them.
    # The normal equations (31 x 31, Cholesky) rather than QR of the stacked Jacobian: cheaper per
    # step on CPU; Levenberg-Marquardt's damping keeps them positive definite.
    linear = lx.Normal(lx.Cholesky()) if params.linear_solver == "cholesky" else lx.QR()
    cls = {"levenberg_marquardt": optx.LevenbergMarquardt, "gauss_newton": optx.GaussNewton, "dogleg": optx.Dogleg}[
        params.solver
    ]
    # optimistix annotates the tolerances as float; traced values work (arithmetic only, above).
    return cls(rtol=params.rtol, atol=params.atol * _RESIDUAL_SCALE, linear_solver=linear)  # type: ignore[arg-type]


# Residuals are in decimetres inside the solve. Levenberg-Marquardt starts with damping 1 relative
# to J^T J; in metres the bone residuals (and J) are small enough that the first steps are heavily
# over-damped, while larger factors overshoot into wrong minima.
_RESIDUAL_SCALE = 10.0


def _prepare_args(graph: PaddedGraph, lengths, init_joints, labelled, label_mask, params: FitParams):
    """The solve's arguments (weights, each bone's candidate edges) and its starting point."""
    dtype = jnp.float32
    seg_a, seg_b, valid = graph_segments(graph)
    seg_a = seg_a.astype(dtype)
    seg_b = seg_b.astype(dtype)
    lengths = jnp.asarray(lengths, dtype)
    label_mask = jnp.asarray(label_mask, bool)
    labels = jnp.where(label_mask[:, None], jnp.asarray(labelled, dtype), 0.0)
    label_w = jnp.where(jnp.asarray(_IS_END_LABEL), params.end_weight, params.inner_weight)
    label_w = (jnp.where(label_mask, label_w, 0.0) * _RESIDUAL_SCALE).astype(dtype)
    bone_w = jnp.where(jnp.asarray(_IS_GIRDLE), params.girdle_weight, params.bone_weight)
    # No graph at all: only the labels pull.
    bone_w = (bone_w * jnp.any(valid) * _RESIDUAL_SCALE).astype(dtype)
    init_joints = jnp.asarray(init_joints, dtype)
    n_cand = min(params.candidates_per_bone, seg_a.shape[0])
    if params.branches:
        # Real[ArrayLike, ""] rules out complex at runtime; mypy reads it as ArrayLike, complex included.
        allow_free = params.free_arm_length > 0  # type: ignore[operator]
        allowed = _branch_edges(graph, jax.lax.stop_gradient(labels), label_mask, allow_free)
        # An arm whose path off the trunk is shorter than ``free_arm_length`` arm lengths lies along
        # the torso: only the labels, the bone lengths and the girdle prior place it.
        arm_len = lengths[ARM_OF_BONE[:, 0]] + lengths[ARM_OF_BONE[:, 1]]
        free = (allowed.astype(dtype) @ edge_lengths(graph).astype(dtype)) >= params.free_arm_length * arm_len
        bone_w = jnp.where(jnp.asarray(ARM_BONES) & ~free, 0.0, bone_w).astype(dtype)
    else:
        allowed = jnp.broadcast_to(valid[None, :], (N_BONES, seg_a.shape[0]))
        free = jnp.ones(N_BONES, bool)
    elbow_w = jnp.where(
        free[ELBOW_BONES], 0.0, params.elbow_hold_weight * params.bone_weight * _RESIDUAL_SCALE * jnp.any(valid)
    ).astype(dtype)
    cand, cand_valid = _candidate_edges(init_joints, seg_a, allowed, n_cand)
    cand_a = seg_a.T[:, cand]  # (3, B, C)
    cand_ab = seg_b.T[:, cand] - cand_a
    cand_inv = 1.0 / jnp.maximum(cand_ab[0] ** 2 + cand_ab[1] ** 2 + cand_ab[2] ** 2, 1e-12)
    args = _Args(
        cand_a,
        cand_ab,
        cand_inv,
        cand_valid,
        lengths,
        labels.T,
        label_w,
        bone_w,
        jnp.asarray(params.huber_delta, dtype),
        jax.lax.stop_gradient(_chart(init_joints)),
        jax.lax.stop_gradient(init_joints[_GIRDLE_JOINT] - init_joints[_GIRDLE_ANCHOR]),
        jnp.asarray(params.girdle_prior_weight * _RESIDUAL_SCALE, dtype),
        jax.lax.stop_gradient(init_joints[ELBOWS]),
        elbow_w,
    )
    y0 = jnp.concatenate([init_joints[PELVIS], jnp.zeros(2 * N_BONES, dtype)])
    return args, y0


def _fit_one(graph: PaddedGraph, lengths, init_joints, labelled, label_mask, params: FitParams):
    args, y0 = _prepare_args(graph, lengths, init_joints, labelled, label_mask, params)
    k = params.samples_per_bone

    def residuals(y, a):
        # One flat vector, not a tuple of four: optimistix maps every operation over the residual's
        # leaves, and each leaf is a separate XLA kernel on CPU.
        return jnp.concatenate(_residual_parts(y, a, k)[2])

    sol: optx.Solution = optx.least_squares(
        residuals,
        _make_solver(params),
        y0,
        args,
        max_steps=params.max_steps,
        throw=False,
        adjoint=optx.ImplicitAdjoint(),
    )
    joints, bone_vec, parts = _residual_parts(sol.value, args, k)
    loss = cast(Array, 0.5 * sum(jnp.sum(p * p) for p in parts) / _RESIDUAL_SCALE**2)  # traced: an Array
    graph_rms = jnp.sqrt(jnp.mean(jnp.sum(bone_vec * bone_vec, axis=0)))
    return FitResult(
        joints=joints,
        result=jnp.asarray(sol.result._value, jnp.int32),
        n_steps=jnp.asarray(sol.stats["num_steps"], jnp.int32),
        loss=loss,
        graph_rms=graph_rms,
    )


fit_joints = jax.jit(_fit_one)
"""Jitted single-frame fit on arrays: ``fit_joints(graph, bone_lengths (14,), init_joints (15,3),
labelled (7,3), label_mask (7,) bool, params) -> FitResult``. Use inside your own ``jit``/``vmap``/
``grad``; :func:`fit_skeleton` is the checked entry point."""

_fit_batch_jit = jax.jit(jax.vmap(_fit_one, in_axes=(0, None, 0, 0, 0, None)))


def fit_skeleton(
    graph: PaddedGraph,
    template: Template | Float[ArrayLike, B],
    init_joints: Float[ArrayLike, "J 3"],
    labelled: Float[ArrayLike, "7 3"],
    label_mask: Bool[ArrayLike, 7] | None = None,
    params: FitParams = FitParams(),
) -> FitResult:
    """Refine one frame's skeleton so that its bones lie on the skeletal graph (paper §3.3).

    - ``graph``: the frame's :class:`~jaxskel.graph.PaddedGraph` (positions in m).
    - ``template``: the subject's :class:`~jaxskel.skeleton.Template`, or its 14 bone lengths (m,
      :data:`~jaxskel.skeleton.BONES` order) as an array, e.g. to differentiate with respect to them.
    - ``init_joints`` (15, 3) m: the starting pose, e.g.
      :func:`jaxskel.fit_init.init_joints_from_labels`. Only its
      bone directions and pelvis are used.
    - ``labelled`` (7, 3) m: the labelled nodes, :data:`~jaxskel.skeleton.LABELLED_JOINTS` order;
      ``label_mask`` (7,) bool which are known (default all).
    - ``params``: :class:`FitParams` (weights, tolerances, solver).

    The fitted bones have exactly the template's lengths. Never raises for a failed solve: check
    ``result`` (0 = success). Differentiable (implicit function theorem) with respect to the bone
    lengths, the graph's positions and the labels. Compiles once per padded size ``M`` and static
    parameters; see :func:`fit_joints` for use inside your own ``jit``/``vmap``/``grad``.
    """
    check_graph(graph)
    return fit_joints(
        graph,
        bone_lengths_of(template),
        check_array(init_joints, (N_JOINTS, 3), "init_joints"),
        check_array(labelled, (N_LABELS, 3), "labelled"),
        mask_or_default(label_mask),
        params,
    )


@jax.jit
def _fit_from_labels_jit(graph, lengths, rest, labelled, label_mask, left_axis, shoulder_axis, params, init_params):
    init = init_one(labelled, label_mask, rest, lengths, graph, left_axis, shoulder_axis, init_params)
    return init, _fit_one(graph, lengths, init, labelled, label_mask, params)


def fit_from_labels(
    graph: PaddedGraph,
    template: Template,
    labelled: Float[ArrayLike, "7 3"],
    label_mask: Bool[ArrayLike, 7] | None = None,
    params: FitParams = FitParams(),
    *,
    left_axis: Float[ArrayLike, 3] | None = None,
    shoulder_axis: Float[ArrayLike, 3] | None = None,
    init_params: InitParams = InitParams(),
) -> tuple[Float[Array, "J 3"], FitResult]:
    """:func:`jaxskel.fit_init.init_joints_from_labels` (with the graph) then :func:`fit_skeleton`,
    as one compiled call: the pipeline's fit stage.

    Arguments are those of the two steps: ``graph``, ``template``, ``labelled``, ``label_mask``
    (default all known) and ``params`` (:class:`FitParams`) as for :func:`fit_skeleton`;
    ``left_axis``, ``shoulder_axis`` and ``init_params`` (:class:`~jaxskel.fit_init.InitParams`) as
    for the initialisation. Returns the initial joints (15, 3) and the :class:`FitResult`. One
    dispatch instead of two, and the initial pose never leaves the device; the float fields of
    both parameter sets are traced, their static fields compiled in.
    """
    check_graph(graph)
    labelled, mask, rest, left, shoulders = init_inputs(labelled, label_mask, template, left_axis, shoulder_axis)
    if not isinstance(init_params, InitParams):
        raise InputError(f"init_params: expected an InitParams, got {type(init_params).__name__}")
    return _fit_from_labels_jit(
        graph, template_lengths(template), rest, labelled, mask, left, shoulders, params, init_params
    )


def _fit_mapped(graphs, lengths, init_joints, labelled, label_mask, params):
    def one(frame):
        graph, init, lab, mask = frame
        return _fit_one(graph, lengths, init, lab, mask, params)

    return jax.lax.map(one, (graphs, init_joints, labelled, label_mask))


_fit_map_jit = jax.jit(_fit_mapped)


def fit_batch(
    graphs: PaddedGraph,
    template: Template | Float[ArrayLike, B],
    init_joints: Float[ArrayLike, "F J 3"],
    labelled: Float[ArrayLike, "F 7 3"],
    label_mask: Bool[ArrayLike, "F 7"] | None = None,
    params: FitParams = FitParams(),
    *,
    vectorize: bool = False,
) -> FitResult:
    """:func:`fit_skeleton` for ``F`` frames in one compiled call; results have a leading ``F``.

    ``graphs`` is a PaddedGraph whose arrays have a leading frame axis (all frames padded to the
    same ``M``); one template for all frames; each frame keeps its own result code and step count.
    ``vectorize=False`` (default) loops over the frames inside the compiled program
    (``lax.map``: per frame about as fast as one :func:`fit_skeleton` call each);
    ``vectorize=True`` uses ``vmap``, slower per frame on CPU (every frame runs as many steps as
    the slowest needs, both branches of the solver's accept/reject run), but it may pay off on an
    accelerator.
    """
    check_graph(graphs, lead=1, name="graphs")
    init_joints = check_array(init_joints, (N_JOINTS, 3), "init_joints", 1)
    labelled = check_array(labelled, (N_LABELS, 3), "labelled", 1)
    n = graphs.positions.shape[0]
    if init_joints.shape[0] != n or labelled.shape[0] != n:
        raise InputError(
            f"fit_batch: frame counts differ: graphs {n}, init_joints {init_joints.shape[0]}, "
            f"labelled {labelled.shape[0]}"
        )
    mask = mask_or_default(label_mask, (n,))
    run = _fit_batch_jit if vectorize else _fit_map_jit
    return run(graphs, bone_lengths_of(template), init_joints, labelled, mask, params)


class SyntheticGraph(NamedTuple):
    """A skeletal graph sampled from a known pose (:func:`sample_graph_from_joints`)."""

    graph: PaddedGraph
    label_nodes: np.ndarray  # (7,) node index of each LABELLED_JOINTS joint

    @property
    def labelled(self) -> np.ndarray:
        """(7, 3) positions of the labelled nodes, m."""
        return np.asarray(self.graph.positions)[self.label_nodes]


def sample_graph_from_joints(
    joints: Float[ArrayLike, "J 3"],
    spacing: float = 0.03,
    max_nodes: int = 256,
    noise: float = 0.0,
    seed: int = 0,
) -> SyntheticGraph:
    """A synthetic skeletal graph of a known pose, for tests, benchmarks and examples.

    Nodes every ~``spacing`` m (default 3 cm) along the 14 bones, a tree rooted at node 0 = the
    Head joint (the top of the head, where scooping starts), each node linked towards the head;
    ``noise`` (m, default 0) adds Gaussian jitter to every node (``seed``). Padded to
    ``max_nodes``; positions float32, parent int32, mask bool, radius float32 (5 cm). Also returns
    the node of each of the seven labelled joints.
    """
    joints = np.asarray(joints, dtype=np.float64)
    if joints.shape != (N_JOINTS, 3) or not np.all(np.isfinite(joints)):
        raise InputError(f"joints: expected finite float[{N_JOINTS},3], got {describe_array(joints)}")
    if not spacing > 0:
        raise InputError(f"spacing: expected a positive distance in m, got {spacing}")
    neighbours: dict[int, list[int]] = {j: [] for j in range(N_JOINTS)}
    for p, c in BONES:
        neighbours[p].append(c)
        neighbours[c].append(p)
    head = JOINT_INDEX["Head"]
    positions, parents = [joints[head]], [-1]
    node_of_joint = {head: 0}
    frontier = [head]
    while frontier:  # breadth first from the head, so parents always come first
        j = frontier.pop(0)
        for k in neighbours[j]:
            if k in node_of_joint:
                continue
            n = max(1, int(round(np.linalg.norm(joints[k] - joints[j]) / spacing)))
            prev = node_of_joint[j]
            for i in range(1, n + 1):
                positions.append(joints[j] + (joints[k] - joints[j]) * i / n)
                parents.append(prev)
                prev = len(positions) - 1
            node_of_joint[k] = prev
            frontier.append(k)
    count = len(positions)
    if count > max_nodes:
        raise InputError(f"max_nodes: the graph needs {count} nodes, got max_nodes={max_nodes}")
    pts = np.asarray(positions)
    if noise > 0:
        pts = pts + np.random.default_rng(seed).normal(0.0, noise, pts.shape)
    pos = np.zeros((max_nodes, 3), np.float32)
    pos[:count] = pts
    parent = np.full(max_nodes, -1, np.int32)
    parent[:count] = parents
    mask = np.zeros(max_nodes, bool)
    mask[:count] = True
    graph = PaddedGraph(
        positions=jnp.asarray(pos),
        parent=jnp.asarray(parent),
        mask=jnp.asarray(mask),
        radius=jnp.asarray(np.where(mask, 0.05, 0.0).astype(np.float32)),
    )
    return SyntheticGraph(graph, np.array([node_of_joint[j] for j in LABEL_JOINT.tolist()], np.int32))
