"""Skeleton refinement (paper §3.3): fit the template skeleton to the skeletal graph.

The paper initialises its skeleton model from the seven labelled graph nodes (head, hands, feet,
neck, pelvis) and then refines the joints "until it fits to the graph" while the bones keep the
template's lengths, attracting the bones to the skeletal graph (instead of to the medial surface
as in its reference [3]). Here that refinement is a nonlinear least-squares problem solved with
optimistix's Levenberg-Marquardt:

* Parameters: the pelvis position and two numbers ``(a_b, c_b)`` per bone (31 in all), the bone's
  direction in a chart around its initial direction ``u_b``: ``w_b = a_b t_b + c_b s_b`` with
  ``t_b, s_b`` perpendicular to ``u_b``, and ``d_b = cos|w_b| u_b + sin|w_b| w_b / |w_b|`` (the
  exponential map: every direction up to half a turn from the start, smooth). Joints follow
  by forward kinematics, ``child = parent + length_b * d_b``, so every bone has exactly the
  template's length whatever the solver does. A free 3-vector per bone (45 numbers) needed a gauge
  residual against its scale, and made every step's normal equations (J^T J, Cholesky) 2-3 times
  larger: on CPU those dominate a step.
* Bone residuals: each bone is sampled at ``samples_per_bone`` interior points, and each sample is
  attracted to the nearest edge of the skeletal graph (the 3-vector from the closest point of that
  edge). The nearest edge is chosen inside the residual, among the ``candidates_per_bone`` edges
  nearest to the bone in the initial pose; the choice carries no gradient, the distance to the
  chosen edge does (the gradient of a min, right almost everywhere). Each bone looks only at its
  own branch of the graph, and an arm only at its branch off the trunk, and only where that part
  is about as long as the arm (``FitParams.free_arm_length``): an arm hanging against the torso
  has no branch of its own in the hull's graph.
* Label residuals: the end joints (Head, HandL, HandR, FootL, FootR) are attracted to their
  labelled nodes, Neck and Pelvis more weakly (eq. 6 places them only roughly).
* Robustness: every residual vector passes through a Huber weight (``huber_delta``): plain least
  squares within ``huber_delta`` of its target, a pull that grows only linearly beyond, so a
  spurious branch or a wrong label cannot drag the skeleton far.

Shapes are fixed (15 joints, 14 bones, ``M`` padded graph nodes) and every float (weights, bone
lengths, tolerances, the graph, the labels) is traced, so a whole sequence compiles once;
:func:`fit_joints` can be ``vmap``-ed and differentiated (optimistix's implicit adjoint) with
respect to the bone lengths, the graph's node positions and the labels. Failures never raise: the
optimistix result code is kept per frame.

Static (recompiles when changed): ``M``, ``samples_per_bone``, ``candidates_per_bone``,
``max_steps``, ``solver``, ``linear_solver``. Traced: everything else.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, ArrayLike, Bool, Float, Int, Real

from jaxskel.errors import InputError, describe_array
from jaxskel.graph import PaddedGraph
from jaxskel.skeleton import BONES, JOINT_INDEX, JOINTS, LABELLED_JOINTS, Template

N_JOINTS = len(JOINTS)
N_BONES = len(BONES)
N_LABELS = len(LABELLED_JOINTS)

_PELVIS = JOINT_INDEX["Pelvis"]
_BONE_PARENT = np.array([p for p, _ in BONES], dtype=np.int32)
_BONE_CHILD = np.array([c for _, c in BONES], dtype=np.int32)
_LABEL_JOINT = np.array([JOINT_INDEX[j] for j in LABELLED_JOINTS], dtype=np.int32)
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
        while k != _PELVIS:
            b = bone_of_child[k]
            a[j, b] = 1.0
            k = BONES[b][0]
    return a


_ANCESTORS = _ancestor_matrix()

SOLVERS = ("levenberg_marquardt", "gauss_newton", "dogleg")
# FitParams.free_arm_length's default (see there).
FREE_ARM_LENGTH = 0.85


class FitParams(eqx.Module):
    """Weights and solver settings of the skeleton fit.

    Float fields are traced (sweeping them does not recompile); fields marked static are part of
    the compiled program.

    - ``bone_weight`` (1.0): weight of each bone sample's pull towards the nearest graph edge.
    - ``girdle_weight`` (0.5): the same for the four shoulder/hip bones, which in a real graph lie
      beside the torso chain rather than on it.
    - ``end_weight`` (2.0): pull of Head, HandL, HandR, FootL, FootR towards their labelled nodes.
    - ``inner_weight`` (0.3): pull of Neck and Pelvis towards their labelled nodes (weak: eq. 6
      places them only roughly).
    - ``huber_delta`` (0.05 m): residual distance beyond which the pull grows linearly, not
      quadratically.
    - ``girdle_prior_weight`` (0 = off; the pipeline uses 1.0): pull of the shoulders (from the
      neck) and hips (from the pelvis) towards their offsets in the initial pose. Where the arms hang against the torso the
      scooped graph has no upper arms, and without this prior the upper arms, drawn to the nearest
      edges, fold the shoulders across the chest (measured on CMU hulls: shoulders ~27 cm off after
      the fit although the initialisation had them within ~3 cm). It biases the girdle towards the
      initialisation, so it is off for graphs that do show the upper arms.
    - ``free_arm_length`` (0.85; with ``branches``): the upper arm and forearm are drawn to their
      branch less the trunk (the graph path head -> pelvis), and only where that part of the
      branch is at least this many times the arm's length (upper arm + forearm). A free arm's
      branch leaves the trunk at the shoulders and is longer than the arm; an arm hanging by the
      torso merges with it in the hull, and its branch leaves the trunk near the hand, a stub that
      would fold the arm onto the spine (the elbows' estimates lay 9-24 cm to the inside of the
      mocap elbows). Measured on every 20th frame of the Table 1 sequences (977 frames): elbows'
      median errors 168 / 100 -> 83 / 68 mm, shoulders' 69 / 63 -> 45 / 46 mm, all joints within
      100 mm in 25.4 -> 37.2 % of frames (0.7: 32.9 %; 0.8-0.9: 36.7-37.3 %; on the frames between,
      25.2 -> 36.4-37.8 %). 0: every bone drawn to its whole branch, as before.
    - ``elbow_hold_weight`` (0.3, a multiple of ``bone_weight``): pull of the elbow of an arm drawn
      to no edge towards its initial position (where the initialisation hangs it). Without it the
      elbow's turn about the shoulder-hand axis is a flat direction of the loss, and the solver ran
      out of steps in 46 of those 977 frames (1 with 0.1-1.0, at the same errors).
    - ``rtol`` (3e-2), ``atol`` (3e-3 m): optimistix's termination tolerances (on the parameters
      and on the residuals). On real graphs Gauss-Newton converges only linearly (large residuals
      remain: arms without graph edges, the girdle prior), and the last steps creep along flat
      directions that do not bring the joints closer to the truth. Measured on 134 pipeline frames
      of the Table 1 sequences against the mocap joints: 3e-3 / 3e-4 took 14 steps (median; 27 at
      the 90th percentile) for a median joint error of 42.2 mm, 1e-2 / 1e-3 10 steps and 42.2 mm,
      3e-2 / 3e-3 8 steps (15) and 41.7 mm; a tight solve (1e-6) took 46 steps for 42.2 mm. On
      synthetic graphs 3e-2 stops within 1.1 mm of the tight solve.
    - ``samples_per_bone`` (static, 3): sample points per bone, at ``(k + 0.5) / K`` of its length.
      On 134 pipeline frames of the Table 1 sequences 3 samples instead of 5 cut the fit's time by
      ~15 % and lowered the median joint error against the mocap joints from 41.7 to 40.0 mm
      (shoulders 86 -> 76 mm): fewer samples near a bone's ends pull it less towards the torso's
      edges where the graph has no upper arm.
    - ``candidates_per_bone`` (static, 32): graph edges nearest to each bone of the initial pose
      among which its samples look for their nearest edge (at most ``M``).
    - ``branches`` (static, True): attract each bone only to its branch of the graph, the tree
      path between the labelled nodes it belongs between (arm and shoulder bones: head to hand;
      leg and hip bones: pelvis to foot; spine and neck: head to pelvis), so that an arm lying
      against the torso is not pulled onto it. False: every edge attracts every bone.
    - ``max_steps`` (static, 50): step budget; running out gives ``nonlinear_max_steps_reached``.
    - ``solver`` (static, ``"levenberg_marquardt"``): one of :data:`SOLVERS`.
    - ``linear_solver`` (static, ``"cholesky"``): ``"cholesky"`` (normal equations) or ``"qr"``.
    """

    bone_weight: Real[ArrayLike, ""] = 1.0
    girdle_weight: Real[ArrayLike, ""] = 0.5
    end_weight: Real[ArrayLike, ""] = 2.0
    inner_weight: Real[ArrayLike, ""] = 0.3
    huber_delta: Real[ArrayLike, ""] = 0.05
    girdle_prior_weight: Real[ArrayLike, ""] = 0.0
    free_arm_length: Real[ArrayLike, ""] = FREE_ARM_LENGTH
    elbow_hold_weight: Real[ArrayLike, ""] = 0.3
    rtol: Real[ArrayLike, ""] = 3e-2
    atol: Real[ArrayLike, ""] = 3e-3
    samples_per_bone: int = eqx.field(static=True, default=3)
    candidates_per_bone: int = eqx.field(static=True, default=32)
    branches: bool = eqx.field(static=True, default=True)
    max_steps: int = eqx.field(static=True, default=50)
    solver: str = eqx.field(static=True, default="levenberg_marquardt")
    linear_solver: str = eqx.field(static=True, default="cholesky")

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


def _graph_segments(graph: PaddedGraph):
    """Edge end points (M,3), (M,3) and validity (M,): edge i joins node i to its parent; a real
    node without a parent (the root) is a zero-length segment, so a one-node graph still attracts."""
    pos = jnp.asarray(graph.positions)
    parent = jnp.asarray(graph.parent)
    mask = jnp.asarray(graph.mask)
    has_parent = parent >= 0
    b = jnp.where(has_parent[:, None], pos[jnp.clip(parent, 0, None)], pos)
    return pos, b, mask


def _dot3(u, v):
    """Dot product over a trailing axis of 3, written out: XLA's CPU reduction over a size-3 axis
    was the most expensive kernel of the solve (tens of microseconds for a few thousand vectors)."""
    return u[..., 0] * v[..., 0] + u[..., 1] * v[..., 1] + u[..., 2] * v[..., 2]


def _norm3(v):
    return jnp.sqrt(_dot3(v, v))


def _segment_d2(points, a, b):
    """Squared distances (P, E) from points (P,3) to segments (E,3)-(E,3).

    Written coordinate by coordinate on (P, E) planes: XLA's CPU code for a trailing axis of 3 is
    several times slower than for these broadcasts.
    """
    ab = b - a
    inv = 1.0 / jnp.maximum(_dot3(ab, ab), 1e-12)
    d = [points[:, k][:, None] - a[:, k][None, :] for k in range(3)]
    u = [ab[:, k][None, :] for k in range(3)]
    t = jnp.clip((d[0] * u[0] + d[1] * u[1] + d[2] * u[2]) * inv[None, :], 0.0, 1.0)
    e = [d[k] - t * u[k] for k in range(3)]
    return e[0] * e[0] + e[1] * e[1] + e[2] * e[2]


def _argmin_last(x):
    """argmin over the last axis as min + compare + max: XLA's CPU argmin (a variadic reduce) cost
    more than the distances it reduces. Ties go to the highest index."""
    hit = x == jnp.min(x, axis=-1, keepdims=True)
    iota = jnp.arange(x.shape[-1], dtype=jnp.float32)
    return jnp.max(jnp.where(hit, iota, -1.0), axis=-1).astype(jnp.int32).clip(0)


def _candidate_edges(joints, seg_a, allowed, n_candidates: int):
    """For each bone of ``joints``, the ``n_candidates`` allowed graph edges nearest to it (B, C)
    and whether each is a real edge. The solve then searches only these: a full search of all
    ``M`` edges at every residual evaluation costs most of the solve's time. Edge i is ranked by
    the distance of its node i to the bone (edges are ~one node spacing long). ``allowed`` (B, M)."""
    joints, seg_a = jax.lax.stop_gradient((joints, seg_a))
    d2 = _segment_d2(seg_a, joints[_BONE_PARENT], joints[_BONE_CHILD]).T  # (B, M)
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
# The upper arms and forearms: with ``FitParams.free_arm_length`` > 0 they are not drawn to the trunk's
# edges (the graph path head -> pelvis).
_ARM_BONES = np.array([JOINTS[c][:-1] in ("Elbow", "Hand") for _, c in BONES])
_BONE_TO = {JOINTS[c]: b for b, (_, c) in enumerate(BONES)}  # bone index by its child joint
# Each arm bone's arm: its upper arm and forearm (other bones: the left arm's, unused).
_ARM_OF_BONE = np.array([[_BONE_TO["Elbow" + side], _BONE_TO["Hand" + side]]
                         for side in (JOINTS[c][-1] if _ARM_BONES[b] else "L" for b, (_, c) in enumerate(BONES))], np.int32)
_TRUNK = np.array([LABELLED_JOINTS.index("Head"), LABELLED_JOINTS.index("Pelvis")], np.int32)
# The shoulder and hip joints and the joints they hang from (the girdle prior).
_GIRDLE_JOINT = np.array([JOINT_INDEX[j] for j in ("ShoulderL", "ShoulderR", "HipL", "HipR")], np.int32)
_GIRDLE_ANCHOR = np.array([JOINT_INDEX[j] for j in ("Neck", "Neck", "Pelvis", "Pelvis")], np.int32)


def _root_paths(parent, mask, nodes):
    """(len(nodes), M) bool: node i lies on the path from ``nodes[k]`` up to the root (itself
    included). Pointer doubling on bit sets: after step k every node holds the set of its
    ancestors less than 2^k levels up, so log2(M) steps cover any tree (not one per level)."""
    m = parent.shape[0]
    words = (m + 31) // 32
    idx = jnp.arange(m, dtype=jnp.uint32)
    own = jnp.where(jnp.arange(words, dtype=jnp.uint32)[None, :] == (idx // 32)[:, None],
                    jnp.left_shift(jnp.uint32(1), idx % 32)[:, None], jnp.uint32(0))  # (M, words)
    up = jnp.where(mask & (parent >= 0), parent, -1)

    def double(_, state):
        anc, up = state
        has = up >= 0
        upc = jnp.clip(up, 0, None)
        return anc | jnp.where(has[:, None], anc[upc], jnp.uint32(0)), jnp.where(has, up[upc], -1)

    # A loop, not unrolled: fused, XLA re-evaluated the whole chain of gathers per element.
    anc, _ = jax.lax.fori_loop(0, max(1, int(np.ceil(np.log2(m)))), double, (own, up))
    rows = anc[nodes][:, idx // 32]  # (len(nodes), M) the word holding each node's bit
    return (jnp.right_shift(rows, (idx % 32)[None, :]) & 1).astype(bool) & mask[None, :]


def _label_paths(graph: PaddedGraph, labels):
    """(7, M) bool: the nodes on the path from each label's node (the node nearest the label) up
    to the root."""
    pos = jnp.asarray(graph.positions)
    mask = jnp.asarray(graph.mask)
    d2 = sum((labels[:, k][:, None] - pos[:, k][None, :]) ** 2 for k in range(3))  # (7, M)
    nodes = _argmin_last(jnp.where(mask[None, :], d2, jnp.inf))
    return _root_paths(jnp.asarray(graph.parent), mask, nodes)


def _edge_lengths(graph: PaddedGraph):
    """(M,) length of each edge (node i to its parent); 0 for the root and padding."""
    a, b, valid = _graph_segments(graph)
    return _norm3(b - a) * valid


def _branch_edges(graph: PaddedGraph, labels, label_mask, arms_off_trunk=False):
    """(B, M) bool: the edges each bone may be attracted to: those on the graph path between the
    labelled nodes of its branch (:data:`_BONE_BRANCH`; each label snapped to its nearest node).
    Every valid edge when a label is missing or the path is empty. ``arms_off_trunk`` (a bool,
    traced or not): the upper arms' and forearms' paths less the trunk's (head to pelvis), where
    that leaves any edge."""
    mask = jnp.asarray(graph.mask)
    on_path = _label_paths(graph, labels)
    a, b = _BONE_BRANCH[:, 0], _BONE_BRANCH[:, 1]
    path = on_path[a] ^ on_path[b]  # edge (i, parent i) is on the path between the two nodes
    trunk = on_path[_TRUNK[0]] ^ on_path[_TRUNK[1]]
    off = path & ~trunk[None, :] & label_mask[_TRUNK[0]] & label_mask[_TRUNK[1]]
    use_off = jnp.asarray(_ARM_BONES) & jnp.any(off, axis=1) & arms_off_trunk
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
    v = joints[_BONE_CHILD] - joints[_BONE_PARENT]
    u = (v / jnp.maximum(_norm3(v), 1e-9)[:, None]).T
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
    samples = (_ANCESTORS[_BONE_PARENT][:, None, :] + t[None, :, None] * eye[:, None, :])
    return np.concatenate([samples.reshape(-1, N_BONES), _ANCESTORS[_LABEL_JOINT], _ANCESTORS]).astype(np.float32)


def _points(y, lengths, chart, n_samples: int):
    """(3, B*K + 7 + 15) points of the pose ``y`` = [pelvis (3), a (B), c (B)] in the bones' charts
    (see :func:`_chart`, :func:`_point_matrix`), coordinates first. Everything in the solve is laid
    out coordinates-first: XLA's CPU kernels for a trailing axis of 3 were several times slower and
    dominated the solve."""
    u, t, s = chart
    pelvis, a, c = y[:3], y[3:3 + N_BONES], y[3 + N_BONES:]
    # The exponential map: turn u by |w| towards w = a t + c s. Uniform up to half a turn, where
    # normalize(u + w) flattens out near a quarter turn (on 134 real frames 9 instead of 4 fits
    # needed more than 20 steps).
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
    idx = _argmin_last(d2)  # (B, K)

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
        tangent = jax.tree.map(
            lambda m: m[0] * ds[0][None] + m[1] * ds[1][None] + m[2] * ds[2][None], per_sample)
    if not all(isinstance(t, SymbolicZero) for t in drest):
        def of_rest(*r):
            return _bone_residual_plain(samples, *r)

        drest = [jnp.zeros_like(p) if isinstance(t, SymbolicZero) else t
                 for p, t in zip(rest, drest)]
        drest = [t if jnp.issubdtype(p.dtype, jnp.inexact) else np.zeros(p.shape, jax.dtypes.float0)
                 for p, t in zip(rest, drest)]
        _, extra = jax.jvp(of_rest, tuple(rest), tuple(drest))
        tangent = jax.tree.map(jnp.add, tangent, extra)
    return out, tangent


def _residual_parts(y, args: _Args, n_samples: int):
    pts = _points(y, args.lengths, args.chart, n_samples)
    n_bone = N_BONES * n_samples
    samples = pts[:, :n_bone].reshape(3, N_BONES, n_samples)
    bone_res, bone_vec = _bone_residual(samples, args.cand_a, args.cand_ab, args.cand_inv,
                                        args.cand_valid, args.bone_w, args.huber_delta)
    label_vec = pts[:, n_bone:n_bone + N_LABELS] - args.labels
    g = _huber_factor(label_vec[0] ** 2 + label_vec[1] ** 2 + label_vec[2] ** 2, args.huber_delta)
    label_res = label_vec * (g * args.label_w)[None]
    joints = pts[:, n_bone + N_LABELS:].T
    girdle_res = args.girdle_weight * (joints[_GIRDLE_JOINT] - joints[_GIRDLE_ANCHOR] - args.girdle_offsets)
    elbow_res = args.elbow_w[:, None] * (joints[_ELBOWS] - args.elbow_hold)
    return joints, bone_vec, (bone_res.reshape(-1), label_res.reshape(-1), girdle_res.reshape(-1), elbow_res.reshape(-1))


def _make_solver(params: FitParams):
    # Tolerances may be traced values: optimistix only does arithmetic with them.
    # The normal equations (31 x 31, Cholesky) instead of QR of the stacked Jacobian: on CPU each
    # step costs a third (measured); Levenberg-Marquardt's damping keeps them positive definite.
    linear = lx.Normal(lx.Cholesky()) if params.linear_solver == "cholesky" else lx.QR()
    cls = {"levenberg_marquardt": optx.LevenbergMarquardt, "gauss_newton": optx.GaussNewton,
           "dogleg": optx.Dogleg}[params.solver]
    return cls(rtol=params.rtol, atol=params.atol * _RESIDUAL_SCALE, linear_solver=linear)


# Residuals are measured in decimetres inside the solve. Levenberg-Marquardt starts with damping 1
# relative to J^T J; in metres the bone residuals (and J) are small enough that the first steps are
# heavily over-damped: decimetres took 7 instead of 10 steps (median, synthetic poses), and larger
# factors began to overshoot into wrong minima.
_RESIDUAL_SCALE = 10.0


def _prepare_args(graph: PaddedGraph, lengths, init_joints, labelled, label_mask, params: FitParams):
    """The solve's arguments (weights, each bone's candidate edges) and its starting point."""
    dtype = jnp.float32
    seg_a, seg_b, valid = _graph_segments(graph)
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
        allowed = _branch_edges(graph, jax.lax.stop_gradient(labels), label_mask, params.free_arm_length > 0)
        # An arm whose path off the trunk is shorter than ``free_arm_length`` arm lengths lies along
        # the torso: only the labels, the bone lengths and the girdle prior place it.
        arm_len = lengths[_ARM_OF_BONE[:, 0]] + lengths[_ARM_OF_BONE[:, 1]]
        free = (allowed.astype(dtype) @ _edge_lengths(graph).astype(dtype)) >= params.free_arm_length * arm_len
        bone_w = jnp.where(jnp.asarray(_ARM_BONES) & ~free, 0.0, bone_w).astype(dtype)
    else:
        allowed = jnp.broadcast_to(valid[None, :], (N_BONES, seg_a.shape[0]))
        free = jnp.ones(N_BONES, bool)
    elbow_w = jnp.where(free[_ELBOW_BONES], 0.0,
                        params.elbow_hold_weight * params.bone_weight * _RESIDUAL_SCALE * jnp.any(valid)).astype(dtype)
    cand, cand_valid = _candidate_edges(init_joints, seg_a, allowed, n_cand)
    cand_a = seg_a.T[:, cand]  # (3, B, C)
    cand_ab = seg_b.T[:, cand] - cand_a
    cand_inv = 1.0 / jnp.maximum(cand_ab[0] ** 2 + cand_ab[1] ** 2 + cand_ab[2] ** 2, 1e-12)
    args = _Args(cand_a, cand_ab, cand_inv, cand_valid, lengths, labels.T, label_w, bone_w,
                 jnp.asarray(params.huber_delta, dtype),
                 jax.lax.stop_gradient(_chart(init_joints)),
                 jax.lax.stop_gradient(init_joints[_GIRDLE_JOINT] - init_joints[_GIRDLE_ANCHOR]),
                 jnp.asarray(params.girdle_prior_weight * _RESIDUAL_SCALE, dtype),
                 jax.lax.stop_gradient(init_joints[_ELBOWS]), elbow_w)
    y0 = jnp.concatenate([init_joints[_PELVIS], jnp.zeros(2 * N_BONES, dtype)])
    return args, y0


def _fit_one(graph: PaddedGraph, lengths, init_joints, labelled, label_mask, params: FitParams):
    args, y0 = _prepare_args(graph, lengths, init_joints, labelled, label_mask, params)
    k = params.samples_per_bone

    def residuals(y, a):
        # One flat vector, not a tuple of four: optimistix maps every operation over the residual's
        # leaves, and each leaf is a separate XLA kernel on CPU (one leaf measured ~10% faster).
        return jnp.concatenate(_residual_parts(y, a, k)[2])

    sol = optx.least_squares(
        residuals, _make_solver(params), y0, args,
        max_steps=params.max_steps, throw=False, adjoint=optx.ImplicitAdjoint(),
    )
    joints, bone_vec, parts = _residual_parts(sol.value, args, k)
    loss = 0.5 * sum(jnp.sum(p * p) for p in parts) / _RESIDUAL_SCALE**2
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


# --------------------------------------------------------------------------------------------
# Initialisation from the seven labelled nodes


def _unit(v, fallback):
    n = jnp.linalg.norm(v)
    ok = n > 1e-6
    return jnp.where(ok, v / jnp.where(ok, n, 1.0), fallback)


def _orthogonal_unit(v, axis, fallback):
    return _unit(v - jnp.dot(v, axis) * axis, fallback)


def _any_perpendicular(n):
    # The world axis least aligned with n, made orthogonal to it.
    e = jnp.eye(3, dtype=n.dtype)[jnp.argmin(jnp.abs(n))]
    return _orthogonal_unit(e, n, e)


_LIMBS = tuple(
    tuple(JOINT_INDEX[j] for j in chain)
    for chain in (("ShoulderL", "ElbowL", "HandL"), ("ShoulderR", "ElbowR", "HandR"),
                  ("HipL", "KneeL", "FootL"), ("HipR", "KneeR", "FootR"))
)
_BONE_OF_CHILD = {c: b for b, (_, c) in enumerate(BONES)}
_LABEL_OF_JOINT = {j: i for i, j in enumerate(_LABEL_JOINT.tolist())}
# Bones of each limb and of the torso (for the per-limb costs of the initialisation's search).
# The initialisation takes an arm's bend from the graph only where its branch off the trunk is at
# least this many times the arm's length; else the elbow hangs. Every 20th Table 1 frame, after
# the fit: all joints within 100 mm 38.3 % -> 47.4 % at 0.85, 50.4 % at 0.7, 48.8 % at 0.6,
# 45.1 % at 0.5 (frames between: 38.4 % -> 46.4 % at 0.85, 49.5 % at 0.7).
_BEND_ARM_LENGTH = 0.7
# Such an arm's elbow is the one, of _N_HANG_BENDS bends, of least height plus its depth's
# distance from _ELBOW_DEPTH in the hull, where the hull is the union of the graph's scoop balls
# (node position, scoop radius) and depth is how far inside a ball a point lies. Why: the lowest
# bend of an arm hanging against the torso lies inside the torso (measured on every 20th Table 1
# frame: such elbows 9.0 cm deep, median, the mocap elbows 4.9 cm), 4.6 cm inwards of the mocap
# elbow; the elbow joint is one arm's thickness inside the body's outline. All joints within
# 100 mm 50.4 -> 58.2 % (frames between, not used to choose: 50.1 -> 57.1 %), elbows 65 / 58 ->
# 57 / 52 mm; 36 bends by height alone: 52.1 % (50.7 %). Depths 0.04-0.06 m and weights 0.5-2
# of the depth term all gave 57.6-58.5 %.
_ELBOW_DEPTH = 0.05
_ELBOW_DEPTH_WEIGHT = 1.0
_N_HANG_BENDS = 36
_ELBOWS = np.array([JOINT_INDEX["ElbowL"], JOINT_INDEX["ElbowR"]])
_ELBOW_BONES = np.array([_BONE_TO["ElbowL"], _BONE_TO["ElbowR"]])
_HAND_LABELS = np.array([LABELLED_JOINTS.index("HandL"), LABELLED_JOINTS.index("HandR")])
_SHOULDER_BONES = np.array([_BONE_TO["ShoulderL"], _BONE_TO["ShoulderR"]])
_LIMB_BONES = tuple((_BONE_OF_CHILD[mid], _BONE_OF_CHILD[end]) for _, mid, end in _LIMBS)
_TORSO_BONES = tuple(b for b in range(N_BONES) if not any(b in lb for lb in _LIMB_BONES))
# The search: 12 bends per limb; with neither the legs' left axis nor all four limb labels, first
# the torso's turn about its up axis (8 turns, each with the best of 4 bends per limb), then the
# fine bends for that turn and for its half-turn flip.
_N_YAW = 8
_N_COARSE_BENDS = 4
_N_BENDS = 12
_LIMB_END_LABELS = np.array([LABELLED_JOINTS.index(j) for j in ("HandL", "HandR", "FootL", "FootR")])
_INIT_SAMPLES = 3  # per bone
# Squared distance (m^2) beyond which a sample stops counting: one far-off limb (a bend not yet
# right, a label on a spurious branch) must not outvote the rest.
_INIT_COST_CAP = 0.05**2


def _nearest_node_d2(points, nodes):
    """Squared distance (P,) from each point (P,3) to the nearest node (M,3) (padding rows moved far
    away by the caller). Written coordinate by coordinate on the (P, M) plane, which XLA fuses into
    one loop; the |p|^2 + |n|^2 - 2 p.n form needs a matrix product over an axis of 3, a library
    call on XLA CPU."""
    d2 = sum((points[:, k][:, None] - nodes[:, k][None, :]) ** 2 for k in range(3))
    return jnp.min(d2, axis=1)


def _init_one(labelled, label_mask, rest, lengths, graph: PaddedGraph | None, left_axis=None, shoulder_axis=None):
    dtype = jnp.float32
    rest = jnp.asarray(rest, dtype)
    lengths = jnp.asarray(lengths, dtype)
    mask = jnp.asarray(label_mask, bool)
    lab = jnp.where(mask[:, None], jnp.asarray(labelled, dtype), 0.0)

    def label(name):
        i = LABELLED_JOINTS.index(name)
        return lab[i], mask[i]

    head, has_head = label("Head")
    neck_l, has_neck = label("Neck")
    pelvis_l, has_pelvis = label("Pelvis")
    # Missing torso labels: place the rest pose by whatever torso label there is.
    rest_rel = rest - rest[_PELVIS][None, :]
    anchor = jnp.where(has_pelvis, pelvis_l,
                       jnp.where(has_neck, neck_l - rest_rel[JOINT_INDEX["Neck"]],
                                 jnp.where(has_head, head - rest_rel[JOINT_INDEX["Head"]],
                                           rest[_PELVIS])))
    neck_target = jnp.where(has_neck, neck_l, anchor + rest_rel[JOINT_INDEX["Neck"]])

    # Body frames of the rest pose and of the subject: up (pelvis -> neck), lateral (right -> left).
    def side(p):
        return (p[JOINT_INDEX["ShoulderL"]] - p[JOINT_INDEX["ShoulderR"]]
                + p[JOINT_INDEX["HipL"]] - p[JOINT_INDEX["HipR"]])

    up_r = _unit(rest_rel[JOINT_INDEX["Neck"]], jnp.array([0.0, 0.0, 1.0], dtype))
    lat_r = _orthogonal_unit(side(rest), up_r, _any_perpendicular(up_r))
    fwd_r = jnp.cross(up_r, lat_r)
    up = _unit(neck_target - anchor, up_r)
    lr = jnp.zeros(3, dtype)
    for left, right, w in (("FootL", "FootR", 2.0), ("HandL", "HandR", 1.0)):
        (pl, hl), (pr, hr) = label(left), label(right)
        lr = lr + jnp.where(hl & hr, w, 0.0) * (pl - pr)
    lat0 = _orthogonal_unit(lr, up, _orthogonal_unit(lat_r, up, _any_perpendicular(up)))
    # The legs' hinges (match's left/right rule) give the body's left whatever the stride; the hands'
    # and feet's differences lean towards the walking direction by the stride.
    hinged = jnp.zeros((), bool)
    if left_axis is not None:
        left_axis = jnp.asarray(left_axis, dtype)
        hinged = jnp.linalg.norm(left_axis) > 0.5
        lat0 = jnp.where(hinged, _orthogonal_unit(left_axis, up, lat0), lat0)
    # The shoulders' own left-right axis (the chest's, :func:`jaxskel.pipeline.chest_axis`): the
    # upper body turns against the hips (a boxer's guard, a throw), and the legs' hinges turn with
    # the feet's stance. Its sign comes from the torso's.
    has_shoulder_axis = jnp.zeros((), bool)
    if shoulder_axis is not None:
        shoulder_axis = jnp.asarray(shoulder_axis, dtype)
        has_shoulder_axis = jnp.linalg.norm(shoulder_axis) > 0.5

    def frame_rotation(lat):  # the rest pose's (up, lateral, forward) frame to the subject's
        return jnp.stack([up, lat, jnp.cross(up, lat)], axis=1) @ jnp.stack([up_r, lat_r, fwd_r], axis=0)

    def pose_for(lat, bends):
        """Joints for a torso facing ``lat`` (left) and each limb's bend turned by ``bends`` (4,) rad
        about its root-to-end axis from the template's bend."""
        fwd = jnp.cross(up, lat)
        rest_bones = rest[_BONE_CHILD] - rest[_BONE_PARENT]
        rest_dir = rest_bones @ frame_rotation(lat).T  # rest directions, turned
        lat_s = _orthogonal_unit(jnp.where(has_shoulder_axis, shoulder_axis, lat), up, lat)
        lat_s = jnp.where(jnp.dot(lat_s, lat) < 0, -lat_s, lat_s)
        rest_dir = rest_dir.at[_SHOULDER_BONES].set(rest_bones[_SHOULDER_BONES] @ frame_rotation(lat_s).T)
        rest_dir = rest_dir / jnp.maximum(jnp.linalg.norm(rest_dir, axis=-1, keepdims=True), 1e-9)
        joints = [None] * N_JOINTS
        joints[_PELVIS] = anchor

        def place(child, direction):
            b = _BONE_OF_CHILD[child]
            joints[child] = joints[BONES[b][0]] + lengths[b] * _unit(direction, rest_dir[b])

        place(JOINT_INDEX["Neck"], neck_target - anchor)
        place(JOINT_INDEX["Head"], jnp.where(has_head, head - joints[JOINT_INDEX["Neck"]],
                                             rest_dir[_BONE_OF_CHILD[JOINT_INDEX["Head"]]]))
        for root, _, _ in _LIMBS:
            place(root, rest_dir[_BONE_OF_CHILD[root]])
        # Two-bone inverse kinematics towards the labelled end node (the rest pose's end when it
        # is unknown); the elbow/knee lies on a circle about the root-to-end axis.
        for i, (root, mid, end) in enumerate(_LIMBS):
            b1, b2 = _BONE_OF_CHILD[mid], _BONE_OF_CHILD[end]
            l1, l2 = lengths[b1], lengths[b2]
            s = joints[root]
            target, has_target = lab[_LABEL_OF_JOINT[end]], mask[_LABEL_OF_JOINT[end]]
            target = jnp.where(has_target, target, s + l1 * rest_dir[b1] + l2 * rest_dir[b2])
            n = _unit(target - s, rest_dir[b1])
            d = jnp.clip(jnp.linalg.norm(target - s), jnp.abs(l1 - l2) + 1e-4, l1 + l2 - 1e-4)
            a = (l1 * l1 - l2 * l2 + d * d) / (2.0 * d)
            h = jnp.sqrt(jnp.maximum(l1 * l1 - a * a, 0.0))
            default_bend = fwd if JOINTS[mid].startswith("Knee") else -fwd
            bend = _orthogonal_unit(rest_dir[b1], n, _orthogonal_unit(default_bend, n, _any_perpendicular(n)))
            bend = _rotate_about(bend, n, bends[i])
            joints[mid] = s + a * n + h * bend
            place(end, target - joints[mid])
        return jnp.stack(joints)

    if graph is None:
        return pose_for(lat0, jnp.zeros(len(_LIMBS), dtype))

    # With a graph: score candidate poses by how close their bones lie to the graph's nodes.
    valid = jnp.asarray(graph.mask)
    have_graph = jnp.any(valid)
    # Centred (fewer float32 digits lost); padding rows 1 km away instead of a mask on every distance.
    nodes = jnp.where(valid[:, None], jnp.asarray(graph.positions, dtype) - anchor[None, :], 1e3)
    t = (jnp.arange(_INIT_SAMPLES, dtype=dtype) + 0.5) / _INIT_SAMPLES

    # The arms' bones are scored against the nodes off the trunk (the path between the Head and
    # Pelvis labels), as the fit draws them (FitParams.free_arm_length): an arm hanging against the
    # torso otherwise picks the bend that lays it on the spine. Every 20th Table 1 frame, after
    # the fit: elbows 83 / 68 -> 81 / 66 mm, all joints within 100 mm 37.2 -> 38.3 % (frames
    # between: 37.6 -> 38.4 %).
    on_path = _label_paths(graph, lab)
    trunk = (on_path[_TRUNK[0]] ^ on_path[_TRUNK[1]]) & mask[_TRUNK[0]] & mask[_TRUNK[1]]
    arm_nodes = jnp.where(trunk[:, None], 1e3, nodes)

    def bone_costs(joints, bones=np.arange(N_BONES)):  # capped squared distances of each bone's samples
        p, c = joints[_BONE_PARENT[bones]] - anchor[None, :], joints[_BONE_CHILD[bones]] - anchor[None, :]
        pts = (p[:, None, :] + t[None, :, None] * (c - p)[:, None, :]).reshape(-1, 3)
        arm = np.repeat(_ARM_BONES[bones], _INIT_SAMPLES)
        d2 = jnp.concatenate([_nearest_node_d2(pts[~arm], nodes), _nearest_node_d2(pts[arm], arm_nodes)])
        order = np.argsort(np.concatenate([np.flatnonzero(~arm), np.flatnonzero(arm)]))
        return jnp.minimum(d2[order], _INIT_COST_CAP).reshape(len(bones), _INIT_SAMPLES).sum(axis=1)

    def limb_and_torso_costs(lat, bend):
        bc = bone_costs(pose_for(lat, jnp.full(len(_LIMBS), bend)))
        limbs = jnp.stack([bc[b1] + bc[b2] for b1, b2 in _LIMB_BONES])
        return limbs, sum(bc[b] for b in _TORSO_BONES)

    limb_bones = np.array([b for pair in _LIMB_BONES for b in pair])

    def limb_costs(lat, bend):  # (4,): the limbs' bones only
        bc = bone_costs(pose_for(lat, jnp.full(len(_LIMBS), bend)), limb_bones)
        return bc[0::2] + bc[1::2]

    radius = jnp.where(valid, jnp.asarray(graph.radius, dtype), -1e3)

    def hanging_costs(lat, bend):  # (2,): each elbow's height plus its depth's distance from _ELBOW_DEPTH
        elbows = pose_for(lat, jnp.full(len(_LIMBS), bend))[_ELBOWS] - anchor[None, :]
        dist = jnp.sqrt(sum((elbows[:, k][:, None] - nodes[:, k][None, :]) ** 2 for k in range(3)))  # (2, M)
        depth = jnp.max(radius[None, :] - dist, axis=1)
        return elbows[:, 2] + _ELBOW_DEPTH_WEIGHT * jnp.abs(depth - _ELBOW_DEPTH)

    fine = jnp.arange(_N_BENDS, dtype=dtype) * (2 * np.pi / _N_BENDS)
    hang_bends = jnp.arange(_N_HANG_BENDS, dtype=dtype) * (2 * np.pi / _N_HANG_BENDS)

    # An arm whose branch off the trunk is shorter than _BEND_ARM_LENGTH arm lengths lies along
    # the torso, and its branch says nothing of the bend: its elbow hangs at the side of the hull
    # (_ELBOW_DEPTH).
    # (The fit draws an arm to its branch only from FitParams.free_arm_length, 0.85, up.)
    arm_paths = (on_path[_TRUNK[0]][None, :] ^ on_path[_HAND_LABELS]) & ~trunk[None, :]  # (2, M)
    arm_lengths = lengths[_ARM_OF_BONE[_ELBOW_BONES, 0]] + lengths[_ARM_OF_BONE[_ELBOW_BONES, 1]]
    known = mask[_TRUNK[0]] & mask[_TRUNK[1]] & mask[_HAND_LABELS]
    bend_from_graph = ~known | (arm_paths.astype(dtype) @ _edge_lengths(graph).astype(dtype) >= _BEND_ARM_LENGTH * arm_lengths)

    def labels_axis():
        """The torso keeps the labels' left-right axis; the graph picks each limb's bend only (an
        arm along the torso hangs its elbow)."""
        bends = fine[jnp.argmin(jax.vmap(lambda bd: limb_costs(lat0, bd))(fine), axis=0)]
        hanging = hang_bends[jnp.argmin(jax.vmap(lambda bd: hanging_costs(lat0, bd))(hang_bends), axis=0)]
        return lat0, bends.at[:2].set(jnp.where(bend_from_graph, bends[:2], hanging))

    def searched_axis():
        """Turns of the torso about the up axis, each with the best of a few bends per limb, then
        the best turn against its half-turn flip with the fine bends (shoulders and hips look the
        same turned half round: only the limbs tell them apart)."""
        turns = jnp.arange(_N_YAW, dtype=dtype) * (2 * np.pi / _N_YAW)
        lats = jax.vmap(lambda ang: _rotate_about(lat0, up, ang))(turns)
        coarse = jnp.arange(_N_COARSE_BENDS, dtype=dtype) * (2 * np.pi / _N_COARSE_BENDS)
        limbs, torso = jax.vmap(lambda lat: jax.vmap(lambda bd: limb_and_torso_costs(lat, bd))(coarse))(lats)
        best = jnp.argmin(torso[:, 0] + jnp.min(limbs, axis=1).sum(axis=1))
        pair = jnp.stack([lats[best], -lats[best]])
        limbs, torso = jax.vmap(lambda lat: jax.vmap(lambda bd: limb_and_torso_costs(lat, bd))(fine))(pair)
        pick = jnp.argmin(torso[:, 0] + jnp.min(limbs, axis=1).sum(axis=1))
        return pair[pick], fine[jnp.argmin(limbs[pick], axis=0)]

    # With the legs' left axis, or with both hands and both feet labelled, that axis is kept: a
    # search for the turn whose bones lie closest to the graph picks wrong turns on scooped hulls,
    # where arms hanging by the torso lie near its nodes whichever side they start from (on every
    # 70th frame of the Table 1 sequences, initial shoulders were 13 cm from ground truth with the
    # search, 8 cm with the hands' and feet's axis, 5.5 cm with the legs' axis). With neither, the
    # axis rests on one pair of labels (crossed legs turn it), and the search decides.
    sided = jnp.all(mask[_LIMB_END_LABELS]) | hinged
    lat, bends = jax.lax.cond(sided, labels_axis, searched_axis)
    lat = jnp.where(have_graph, lat, lat0)
    bends = jnp.where(have_graph, bends, 0.0)
    return pose_for(lat, bends)


def _rotate_about(v, axis, angle):
    """Rodrigues' rotation of v about the unit axis."""
    return (v * jnp.cos(angle) + jnp.cross(axis, v) * jnp.sin(angle)
            + axis * jnp.dot(axis, v) * (1.0 - jnp.cos(angle)))


@jax.jit
def _init_jit(labelled, label_mask, rest, lengths, left_axis, shoulder_axis):
    return _init_one(labelled, label_mask, rest, lengths, None, left_axis, shoulder_axis)


@jax.jit
def _init_graph_jit(labelled, label_mask, rest, lengths, graph, left_axis, shoulder_axis):
    return _init_one(labelled, label_mask, rest, lengths, graph, left_axis, shoulder_axis)


# --------------------------------------------------------------------------------------------
# Public entry points


@functools.lru_cache(maxsize=32)
def _template_lengths(template: Template) -> Array:
    # Templates are immutable and hashed by identity: convert each once, not on every frame.
    return jnp.asarray(template.bone_lengths, jnp.float32)


@functools.lru_cache(maxsize=32)
def _template_rest(template: Template) -> Array:
    return jnp.asarray(template.rest_positions, jnp.float32)


def _bone_lengths_of(template, name="template") -> Array:
    if isinstance(template, Template):
        return _template_lengths(template)
    shape = getattr(template, "shape", None)
    lengths = template if shape is not None else np.asarray(template, np.float32)
    if lengths.shape != (N_BONES,):
        raise InputError(f"{name}: expected a Template or {N_BONES} bone lengths, got {describe_array(template)}")
    return lengths


def _check(x, shape, name, lead: int = 0, dtype=None):
    arr = x if hasattr(x, "shape") and hasattr(x, "dtype") else np.asarray(x)
    want_bool = dtype is bool
    if arr.ndim != lead + len(shape) or tuple(arr.shape[lead:]) != shape or (arr.dtype == bool) != want_bool:
        dims = ",".join(["F"] * lead + [str(n) for n in shape])
        raise InputError(f"{name}: expected {'bool' if want_bool else 'float'}[{dims}], got {describe_array(x)}")
    return arr


_ALL_LABELS: list = []  # lazily created constant mask (creating jax arrays at import is avoided)


def _mask_or_default(label_mask, lead: tuple = ()):
    if label_mask is not None:
        return _check(label_mask, (N_LABELS,), "label_mask", len(lead), bool)
    if lead:
        return jnp.ones(lead + (N_LABELS,), bool)
    if not _ALL_LABELS:
        _ALL_LABELS.append(jnp.ones(N_LABELS, bool))
    return _ALL_LABELS[0]


def _check_graph(graph, lead: int = 0, name: str = "graph"):
    if not isinstance(graph, PaddedGraph):
        raise InputError(f"{name}: expected a PaddedGraph, got {type(graph).__name__}")
    pos = graph.positions
    if getattr(pos, "ndim", None) != lead + 2 or pos.shape[-1] != 3:
        raise InputError(f"{name}.positions: expected float[{'F,' * lead}M,3], got {describe_array(pos)}")
    for field in ("parent", "mask", "radius"):
        arr = getattr(graph, field)
        if tuple(getattr(arr, "shape", ())) != tuple(pos.shape[:-1]):
            raise InputError(f"{name}.{field}: expected shape {tuple(pos.shape[:-1])}, got {describe_array(arr)}")


def _init_inputs(labelled, label_mask, template, left_axis, shoulder_axis=None):
    """The initialisation's checked inputs: labelled (7, 3), mask (7,), the template's rest pose,
    the left axis (zeros when not given: the torso then follows the labels) and the shoulders' axis
    (zeros when not given: the shoulders turn with the torso)."""
    labelled = _check(labelled, (N_LABELS, 3), "labelled")
    mask = _mask_or_default(label_mask)
    if not isinstance(template, Template):
        raise InputError(f"template: expected a Template, got {type(template).__name__}")
    left = np.zeros(3, np.float32) if left_axis is None else _check(left_axis, (3,), "left_axis")
    shoulders = np.zeros(3, np.float32) if shoulder_axis is None else _check(shoulder_axis, (3,), "shoulder_axis")
    return labelled, mask, _template_rest(template), left, shoulders


def init_joints_from_labels(
    labelled: Float[ArrayLike, "7 3"],
    template: Template,
    graph: PaddedGraph | None = None,
    label_mask: Bool[ArrayLike, "7"] | None = None,
    *,
    bone_lengths: Float[ArrayLike, "B"] | None = None,
    left_axis: Float[ArrayLike, "3"] | None = None,
    shoulder_axis: Float[ArrayLike, "3"] | None = None,
) -> Float[Array, "J 3"]:
    """Initial joints (15, 3) m from the seven labelled nodes (paper §3.3).

    ``labelled`` holds the positions (m) of the nodes labelled as
    :data:`~jaxskel.skeleton.LABELLED_JOINTS` (Head, HandL, HandR, FootL, FootR, Neck, Pelvis);
    ``label_mask`` (default: all known) marks which are known. The pelvis goes on its node and the
    torso is turned so that pelvis -> neck points at the neck node, with the left-right axis
    following the feet and hands labels; the head points at its node; shoulders and hips take the
    template's rest offsets, turned with the torso. Elbows and knees come from two-bone inverse
    kinematics towards the hand and foot nodes: bent as in the template, or, when ``graph`` is
    given, along whichever of 12 bends around the shoulder-hand (hip-foot) axis puts the limb's
    bones closest to the graph (an arm's: to the nodes off the trunk). An arm whose branch off the
    trunk is shorter than 0.7 arm lengths lies along the torso, and its elbow hangs at the side of
    the hull: of 36 bends, the one of least height plus distance of its depth in the union of the
    graph's scoop balls from 5 cm. Bone lengths are exactly the template's (or ``bone_lengths``).
    ``left_axis`` (3,), e.g. :attr:`jaxskel.match.Labels.left_axis`: the subject's left from the
    legs' hinges; when given (non-zero) the torso's left-right axis follows it instead of the
    hands' and feet's differences, which a walking stride turns. ``shoulder_axis`` (3,), e.g.
    :func:`jaxskel.pipeline.chest_axis`: the shoulders' left-right axis (either sign; the torso's
    decides), when given (non-zero); else the shoulders turn with the torso.
    Jitted; the template's values are traced.
    """
    labelled, mask, rest, left, shoulders = _init_inputs(labelled, label_mask, template, left_axis, shoulder_axis)
    lengths = _bone_lengths_of(template if bone_lengths is None else bone_lengths, "bone_lengths")
    if graph is None:
        return _init_jit(labelled, mask, rest, lengths, left, shoulders)
    _check_graph(graph)
    return _init_graph_jit(labelled, mask, rest, lengths, graph, left, shoulders)


def fit_skeleton(
    graph: PaddedGraph,
    template: Template | Float[ArrayLike, "B"],
    init_joints: Float[ArrayLike, "J 3"],
    labelled: Float[ArrayLike, "7 3"],
    label_mask: Bool[ArrayLike, "7"] | None = None,
    params: FitParams = FitParams(),
) -> FitResult:
    """Refine one frame's skeleton so that its bones lie on the skeletal graph (paper §3.3).

    - ``graph``: the frame's :class:`~jaxskel.graph.PaddedGraph` (positions in m).
    - ``template``: the subject's :class:`~jaxskel.skeleton.Template`, or its 14 bone lengths (m,
      :data:`~jaxskel.skeleton.BONES` order) as an array, e.g. to differentiate with respect to them.
    - ``init_joints`` (15, 3) m: the starting pose, e.g. :func:`init_joints_from_labels`. Only its
      bone directions and pelvis are used.
    - ``labelled`` (7, 3) m: the labelled nodes, :data:`~jaxskel.skeleton.LABELLED_JOINTS` order;
      ``label_mask`` (7,) bool which are known (default all).
    - ``params``: :class:`FitParams` (weights, tolerances, solver).

    The fitted bones have exactly the template's lengths. Never raises for a failed solve: check
    ``result`` (0 = success). Differentiable (implicit function theorem) with respect to the bone
    lengths, the graph's positions and the labels. Compiles once per padded size ``M`` and static
    parameters; see :func:`fit_joints` for use inside your own ``jit``/``vmap``/``grad``.
    """
    _check_graph(graph)
    return fit_joints(graph, _bone_lengths_of(template), _check(init_joints, (N_JOINTS, 3), "init_joints"),
                      _check(labelled, (N_LABELS, 3), "labelled"), _mask_or_default(label_mask), params)


@jax.jit
def _fit_from_labels_jit(graph, lengths, rest, labelled, label_mask, left_axis, shoulder_axis, params):
    init = _init_one(labelled, label_mask, rest, lengths, graph, left_axis, shoulder_axis)
    return init, _fit_one(graph, lengths, init, labelled, label_mask, params)


def fit_from_labels(
    graph: PaddedGraph,
    template: Template,
    labelled: Float[ArrayLike, "7 3"],
    label_mask: Bool[ArrayLike, "7"] | None = None,
    params: FitParams = FitParams(),
    *,
    left_axis: Float[ArrayLike, "3"] | None = None,
    shoulder_axis: Float[ArrayLike, "3"] | None = None,
) -> tuple[Float[Array, "J 3"], FitResult]:
    """:func:`init_joints_from_labels` (with the graph) then :func:`fit_skeleton`, as one compiled
    call: the pipeline's fit stage. Returns the initial joints and the fit. One dispatch instead
    of two, and the initial pose never leaves the device."""
    _check_graph(graph)
    labelled, mask, rest, left, shoulders = _init_inputs(labelled, label_mask, template, left_axis, shoulder_axis)
    return _fit_from_labels_jit(graph, _template_lengths(template), rest, labelled, mask, left, shoulders, params)


def _fit_mapped(graphs, lengths, init_joints, labelled, label_mask, params):
    def one(frame):
        graph, init, lab, mask = frame
        return _fit_one(graph, lengths, init, lab, mask, params)

    return jax.lax.map(one, (graphs, init_joints, labelled, label_mask))


_fit_map_jit = jax.jit(_fit_mapped)


def fit_batch(
    graphs: PaddedGraph,
    template: Template | Float[ArrayLike, "B"],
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
    ``vectorize=True`` uses ``vmap``, which on the project's 2-core CPU measured 2-10 times slower
    per frame (every frame runs as many steps as the slowest needs, both branches of the solver's
    accept/reject run, and the batched linear algebra is multi-threaded on a shared machine), but
    may pay off on an accelerator.
    """
    _check_graph(graphs, lead=1, name="graphs")
    init_joints = _check(init_joints, (N_JOINTS, 3), "init_joints", 1)
    labelled = _check(labelled, (N_LABELS, 3), "labelled", 1)
    n = graphs.positions.shape[0]
    if init_joints.shape[0] != n or labelled.shape[0] != n:
        raise InputError(f"fit_batch: frame counts differ: graphs {n}, init_joints {init_joints.shape[0]}, "
                         f"labelled {labelled.shape[0]}")
    mask = _mask_or_default(label_mask, (n,))
    run = _fit_batch_jit if vectorize else _fit_map_jit
    return run(graphs, _bone_lengths_of(template), init_joints, labelled, mask, params)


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
    neighbours = {j: [] for j in range(N_JOINTS)}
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
    graph = PaddedGraph(positions=jnp.asarray(pos), parent=jnp.asarray(parent), mask=jnp.asarray(mask),
                        radius=jnp.asarray(np.where(mask, 0.05, 0.0).astype(np.float32)))
    return SyntheticGraph(graph, np.array([node_of_joint[j] for j in _LABEL_JOINT.tolist()], np.int32))
