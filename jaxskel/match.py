"""End-node labelling of a skeletal graph (paper §3.2 and the interior nodes of §3.3).

The graph's end nodes are sorted by their geodesic distance to the root (the top of the head), the
matrix ``D`` of geodesic distances between them (eq. 1) is compared row by row with the template's
``D'`` by dynamic time warping (eqs. 2-3), the cost matrix ``C`` (eq. 4) is solved by the Hungarian
algorithm, left and right are decided from the body's own geometry, and the neck and pelvis are the
nodes whose distances to the five labelled end nodes best match the template's (eqs. 5-6).

The work is split so that each part can be timed on its own:

1. :func:`graph_geodesics` and :func:`cost_matrix` (jitted, fixed shapes): distances, ``D``, ``C``;
2. :func:`assign_end_nodes` (NumPy/SciPy, outside jit): Hungarian assignment and rejection;
3. :func:`interior_and_sides` (jitted): left/right and the neck and pelvis nodes.

:func:`label_graph` chains them and returns :class:`Labels`.

Geodesics on a tree are exact without Dijkstra: with ``S[i, k]`` true when ``k`` is ``i`` or one of
its ancestors (found by pointer jumping in ``ceil(log2 M)`` steps) and ``e[k]`` the length of the edge
from ``k`` to its parent, the path from ``i`` to ``j`` is made of the edges of the nodes that are
ancestors of exactly one of them, so ``gd(i, j) = depth[i] + depth[j] - 2 (S e) S^T [i, j]``.

Where the defaults depart from the paper's letter (each can be switched back), chosen by
measurement on real scooped graphs (render -> carve -> scoop -> prune of CMU frames; see
``experiments/labelling_accuracy.py``):

- D' crosses the torso in straight lines (``template_descriptors(paths="straight")``): a voxel
  graph's centre line does not detour through a neck or pelvis joint; the bone paths
  (``paths="bones"``) make D' 20-60 cm too long for every pair involving a hand.
- Head hypotheses (``MatchOptions.head_candidates``, ``head_switch_ratio``): the highest voxel, the
  root, is a hand when the arms are raised; the root and the end nodes nearest it each serve as
  the reference of the sort, and another one replaces the root only when its assignment costs far
  less. The reference is the head (``head_is_root``) instead of a column the Hungarian may fill.
- ``normalize_scale``: the template is resized to the graph's head-to-foot length (a jagged graph
  is longer than its skeleton) once the head is chosen; the head itself is chosen on raw lengths.
- A loose rejection rule (a hand's distance from the head varies from 0.6 to 1.8 times the
  template's on real graphs); eq. 6's argmin restricted to the nodes on the paths to the labelled
  end nodes; left and right decided from the legs' hinges and the arms' own branches.

:data:`PAPER_OPTIONS` with ``template_descriptors(template, paths="bones")`` is the paper's method.

Static (a change recompiles): the padded size ``M``, ``max_end_nodes``, ``head_candidates``, the
local cost (name or callable), hard versus soft DTW, ``root_always_end``, ``normalize_scale``,
``left_right``, ``arm_axis``, ``arm_anchor``. Traced: every float (``cost_param``, ``gamma``, the
template's lengths); ``head_switch_ratio`` and the rejection thresholds act on the host.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int
from scipy.optimize import linear_sum_assignment

from jaxskel.errors import InputError, describe_array
from jaxskel.graph import PaddedGraph
from jaxskel.skeleton import END_JOINTS, JOINT_INDEX, LABELLED_JOINTS, Template

_HIGHEST = jax.lax.Precision.HIGHEST  # GPUs would otherwise multiply float32 in TF32 (~1e-3 relative)

# ------------------------------------------------------------------------------------------------
# Local costs c(alpha, beta) of eq. 3


def _abs_cost(alpha, beta, param):
    return jnp.abs(alpha - beta)


def _squared_cost(alpha, beta, param):
    return (alpha - beta) ** 2


# Below 1 micrometre a sum of two distances is zero for the relative cost (no division by zero).
_RELATIVE_FLOOR = 1e-6


def _relative_cost(alpha, beta, param):
    return jnp.abs(alpha - beta) / jnp.maximum(alpha + beta, _RELATIVE_FLOOR)


def _huber_cost(alpha, beta, param):
    residual = jnp.abs(alpha - beta)
    delta = jnp.maximum(param, 1e-9)
    return jnp.where(residual <= delta, residual**2 / (2.0 * delta), residual - 0.5 * delta)


#: Local costs by name, for configs: each is ``c(alpha, beta, param) -> cost``, elementwise.
#: ``abs`` |a-b| (the paper's), ``squared`` (a-b)^2, ``relative`` |a-b|/(a+b) (0 when both are 0),
#: ``huber`` the Huber loss divided by its ``delta = param`` (metres): (a-b)^2/(2 delta) within delta,
#: |a-b| - delta/2 beyond, so it tends to ``abs`` for large differences. Add entries to extend.
LOCAL_COSTS: dict[str, Callable] = {
    "abs": _abs_cost,
    "squared": _squared_cost,
    "relative": _relative_cost,
    "huber": _huber_cost,
}


def resolve_cost(cost: str | Callable) -> Callable:
    """The local cost as ``c(alpha, beta, param)``: a name of :data:`LOCAL_COSTS` or a callable.

    A callable may take ``(alpha, beta)`` or ``(alpha, beta, param)``; it must be elementwise and
    written with ``jax.numpy``. Pass the same callable object each time, or every call recompiles.
    """
    if isinstance(cost, str):
        if cost not in LOCAL_COSTS:
            raise InputError(f"cost: expected one of {sorted(LOCAL_COSTS)} or a callable, got {cost!r}")
        return LOCAL_COSTS[cost]
    if not callable(cost):
        raise InputError(f"cost: expected a name in {sorted(LOCAL_COSTS)} or a callable, got {type(cost).__name__}")
    try:
        n_args = len(inspect.signature(cost).parameters)
    except (TypeError, ValueError):
        n_args = 3
    if n_args == 2:
        return lambda alpha, beta, param: cost(alpha, beta)
    return cost


# ------------------------------------------------------------------------------------------------
# Dynamic time warping (eqs. 2-3)


def _min2(x, y, gamma):
    """min(x, y) (hard DTW, ``gamma`` None) or the soft minimum -gamma log(exp(-x/gamma) + exp(-y/gamma))."""
    if gamma is None:
        return jnp.minimum(x, y)
    return -gamma * jnp.logaddexp(-x / gamma, -y / gamma)


# Hard prefix minima of up to this many entries are a running minimum unrolled row by row: each
# step is one small elementwise op over the whole batch, several times faster on XLA CPU than an
# (n x n) masked reduction or a scan (min is exact, so every method gives the same bits). Soft
# minima of up to _TRIANGLE_MAX entries use the masked reduction; longer sequences a scan.
_RUNNING_MAX = 16
_TRIANGLE_MAX = 64
_UNROLL_COLUMNS = 16


def _prefix_min(v: Float[Array, "A *batch"], gamma) -> Float[Array, "A *batch"]:
    """out[i] = (soft) min of v[0..i], along the first axis (the trailing axes are a batch)."""
    n = v.shape[0]
    if gamma is None:
        if n <= _RUNNING_MAX:
            out = [v[0]]
            for i in range(1, n):
                out.append(jnp.minimum(out[-1], v[i]))
            return jnp.stack(out)
        return jax.lax.cummin(v, axis=0)
    if n <= _TRIANGLE_MAX:  # reduced along the last axis, so the sums keep their float order
        lower = jnp.arange(n)[None, :] <= jnp.arange(n)[:, None]
        last = jnp.moveaxis(v, 0, -1)[..., None, :]
        masked = jnp.where(lower.reshape((1,) * (v.ndim - 1) + (n, n)), last, jnp.inf)
        return jnp.moveaxis(-gamma * jax.nn.logsumexp(-masked / gamma, axis=-1), -1, 0)
    return -gamma * jax.lax.cumlogsumexp(-v / gamma, axis=0)


def _dtw_table(local: Float[Array, "A B *batch"], gamma) -> Float[Array, "A+1 B+1 *batch"]:
    """The whole matrix W of eqs. 2-3 for a local cost matrix ``local[i, j] = c(a_i, b_j)``.

    Column by column: with ``q_i = min(W(i-1, j-1), W(i, j-1))`` the recurrence down a column is
    ``W(i, j) = c_ij + min(q_i, W(i-1, j))``, whose solution is ``W(i, j) = P_i + min_{k<=i}(q_k -
    P_{k-1})`` with ``P`` the prefix sums of ``c_.j``: one vectorised prefix minimum per column
    instead of a cell-by-cell loop. The soft minimum (log-sum-exp) is associative too, so soft-DTW
    uses the same identity. (Differences of prefix sums cost ~1e-7 relative in float32.)

    Trailing axes of ``local`` are a batch of independent tables: the sequence axes lead so that
    every step works on contiguous rows of the whole batch (vmap would put them last, where XLA
    CPU's small strided loops are several times slower).
    """
    n_a, n_b, batch = local.shape[0], local.shape[1], local.shape[2:]
    inf = jnp.full((1,) + batch, jnp.inf, local.dtype)
    lower = (jnp.arange(n_a)[None, :] <= jnp.arange(n_a)[:, None]).astype(local.dtype)
    # P_i per column (XLA CPU cumsum is slow), as one (n_a, n_a) x (n_a, everything else) product.
    sums = jnp.matmul(lower, local.reshape(n_a, -1), precision=_HIGHEST).reshape(local.shape)
    column_0 = jnp.concatenate([jnp.zeros((1,) + batch, local.dtype), jnp.full((n_a,) + batch, jnp.inf, local.dtype)])
    column_1 = jnp.concatenate([inf, sums[:, 0]])  # W(i, 1): only the path straight down

    def column(previous, inputs):
        costs, prefix = inputs
        q = _min2(previous[:-1], previous[1:], gamma)
        current = jnp.concatenate([inf, prefix + _prefix_min(q - (prefix - costs), gamma)])
        return current, current

    if n_b <= _UNROLL_COLUMNS:  # a Python loop: no while loop in the compiled code
        columns = [column_0, column_1]
        for j in range(1, n_b):
            columns.append(column(columns[-1], (local[:, j], sums[:, j]))[0])
        return jnp.stack(columns, axis=1)
    _, rest = jax.lax.scan(column, column_1, (jnp.moveaxis(local[:, 1:], 1, 0), jnp.moveaxis(sums[:, 1:], 1, 0)))
    return jnp.moveaxis(jnp.concatenate([column_0[None], column_1[None], rest], axis=0), 0, 1)


def _dtw_value(a, b, a_len, b_len, cost_fn, cost_param, gamma):
    local = cost_fn(a[:, None], b[None, :], cost_param)
    table = _dtw_table(local, gamma)
    return table[a_len, b_len]


@functools.partial(jax.jit, static_argnames=("cost",))
def _dtw_jit(a, b, a_len, b_len, cost, cost_param, gamma):
    a, b = jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)
    cost_param = jnp.asarray(cost_param, jnp.float32)
    gamma = None if gamma is None else jnp.asarray(gamma, jnp.float32)
    return _dtw_value(a, b, jnp.asarray(a_len, jnp.int32), jnp.asarray(b_len, jnp.int32), resolve_cost(cost),
                      cost_param, gamma)


def dtw_cost(
    a: Float[ArrayLike, "A"],
    b: Float[ArrayLike, "B"],
    a_len: int | Int[ArrayLike, ""] | None = None,
    b_len: int | Int[ArrayLike, ""] | None = None,
    cost: str | Callable = "abs",
    cost_param: float | Float[ArrayLike, ""] = 0.05,
    gamma: float | Float[ArrayLike, ""] | None = None,
) -> Float[Array, ""]:
    """DTW matching cost ``W(a_len, b_len)`` of eqs. 2-3 (jitted).

    ``W(0,0) = 0``, ``W(i,0) = W(0,j) = inf``, ``W(i,j) = c(a_i, b_j) + min(W(i-1,j-1), W(i-1,j),
    W(i,j-1))``. ``a_len``/``b_len`` (default: the full lengths) read a shorter prefix of a padded
    sequence; entries past them are ignored. ``cost``: a name of :data:`LOCAL_COSTS` or a callable
    (see :func:`resolve_cost`); ``cost_param``: its parameter (Huber's delta, metres; default 0.05).
    ``gamma`` (default None = hard DTW): temperature of the soft minimum ``-gamma log sum exp(-x/gamma)``
    of soft-DTW (differentiable; gamma -> 0 gives the hard DTW; traced, so a sweep does not recompile).
    """
    # Arrays and Python scalars go to jit as they are: converting them here costs more than the DTW.
    a = a if hasattr(a, "shape") else np.asarray(a, np.float32)
    b = b if hasattr(b, "shape") else np.asarray(b, np.float32)
    if np.ndim(a) != 1 or np.ndim(b) != 1 or np.shape(a)[0] == 0 or np.shape(b)[0] == 0:
        raise InputError(f"a, b: expected two non-empty 1-D sequences, got {describe_array(a)} and {describe_array(b)}")
    a_len = np.shape(a)[0] if a_len is None else a_len
    b_len = np.shape(b)[0] if b_len is None else b_len
    resolve_cost(cost)  # raises a clear error for a bad name before tracing
    return _dtw_jit(a, b, a_len, b_len, cost, cost_param, gamma)


def soft_dtw_cost(
    a: Float[ArrayLike, "A"],
    b: Float[ArrayLike, "B"],
    gamma: float | Float[ArrayLike, ""],
    a_len: int | Int[ArrayLike, ""] | None = None,
    b_len: int | Int[ArrayLike, ""] | None = None,
    cost: str | Callable = "abs",
    cost_param: float | Float[ArrayLike, ""] = 0.05,
) -> Float[Array, ""]:
    """Soft-DTW: :func:`dtw_cost` with the soft minimum of temperature ``gamma`` (metres for ``abs``)."""
    return dtw_cost(a, b, a_len, b_len, cost, cost_param, gamma)


# ------------------------------------------------------------------------------------------------
# Geodesics on the padded tree


class Geodesics(NamedTuple):
    """Geodesic quantities of one padded graph (a pytree; all fixed shapes, ``N = max_end_nodes``).

    ``depth`` (M,): path length from each node to the root (metres; 0 for padding).
    ``ancestors`` (M, M) bool: ``[i, k]`` when ``k`` is ``i`` or an ancestor of ``i``.
    ``end_nodes`` (N,): graph node indices of the end nodes in ascending ``depth`` (-1 past ``count``).
    ``end_mask`` (N,): which slots of ``end_nodes`` are real. ``count`` (): kept end nodes (<= N).
    ``num_end_nodes`` (): all end nodes of the graph (may exceed N; then the N with the longest
    terminal branches are kept, the root always). ``node_to_end`` (M, N): ``gd(v, end_nodes[k])``
    (0 in padding). ``end_matrix`` (N, N): ``D`` of eq. 1 (0 in padding). ``branch_length`` (M,):
    for an end node, the length of its terminal branch (to the nearest node of degree >= 3 or the
    root). ``valid`` (): the real nodes form one tree rooted at node 0 with in-range parents.
    """

    depth: Float[Array, "M"]
    ancestors: Bool[Array, "M M"]
    end_nodes: Int[Array, "N"]
    end_mask: Bool[Array, "N"]
    count: Int[Array, ""]
    num_end_nodes: Int[Array, ""]
    node_to_end: Float[Array, "M N"]
    end_matrix: Float[Array, "N N"]
    branch_length: Float[Array, "M"]
    valid: Bool[Array, ""]


class _Tree(NamedTuple):
    positions: Array
    mask: Array
    parent: Array  # parent pointer; the root and padding point at themselves
    ancestors: Array
    edge: Array
    depth: Array
    degree: Array
    valid: Array


def _jumps(m: int) -> int:
    return max(1, math.ceil(math.log2(m)))


def _tree_structure(graph: PaddedGraph) -> _Tree:
    """Ancestor sets, depths, degrees and validity of a padded tree, by pointer jumping."""
    positions = jnp.asarray(graph.positions, jnp.float32)
    parent = jnp.asarray(graph.parent, jnp.int32)
    mask = jnp.asarray(graph.mask, bool)
    m = parent.shape[0]
    index = jnp.arange(m, dtype=jnp.int32)
    in_range = (parent >= 0) & (parent < m)
    safe_parent = jnp.where(in_range, parent, index)
    has_parent = mask & in_range & mask[safe_parent] & (index != 0)
    pointer = jnp.where(has_parent, safe_parent, index)
    edge = jnp.where(has_parent, jnp.linalg.norm(positions - positions[pointer], axis=-1), 0.0)

    # After step t, ancestors[i] holds the ancestors up to 2^t - 1 hops away, up[i] is the 2^t-th
    # ancestor and depth[i] the path length to it; ceil(log2 M) steps reach the root from anywhere.
    ancestors, up, depth = jnp.eye(m, dtype=bool), pointer, edge
    for _ in range(_jumps(m)):
        ancestors = ancestors | ancestors[up]
        depth = depth + depth[up]
        up = up[up]

    children = jnp.zeros(m, jnp.int32).at[jnp.where(has_parent, safe_parent, m)].add(1, mode="drop")
    degree = children + has_parent.astype(jnp.int32)
    bad_parent = mask & (index != 0) & ~has_parent
    valid = mask[0] & (parent[0] < 0) & ~jnp.any(bad_parent) & jnp.all(jnp.where(mask, up == 0, True))
    return _Tree(positions, mask, pointer, ancestors, edge, depth, degree, valid)


def _nearest_marked(pointer, marked):
    """For every node, its nearest ancestor-or-self with ``marked`` (..., M) true (pointer jumping;
    the root when none is)."""
    m = pointer.shape[-1]
    index = jnp.arange(m, dtype=jnp.int32)
    jump = jnp.where(marked, index, pointer)
    for _ in range(_jumps(m)):
        jump = jnp.take_along_axis(jump, jump, axis=-1)
    return jump


def _distances_to(tree: _Tree, targets):
    """gd(v, t) for every node v and each target node t: (M, T).

    ``depth[v] + depth[t] - 2 depth[lca(v, t)]``, where lca(v, t) is v's nearest ancestor on t's root
    path: a masked sum of edge lengths, one small matrix product.
    """
    on_path = tree.ancestors[targets].astype(jnp.float32) * tree.edge[None, :]  # (T, M)
    common = jnp.matmul(tree.ancestors.astype(jnp.float32), on_path.T, precision=_HIGHEST)
    return jnp.maximum(tree.depth[:, None] + tree.depth[targets][None, :] - 2.0 * common, 0.0)


@jax.jit
def geodesic_matrix(graph: PaddedGraph) -> Float[Array, "M M"]:
    """Geodesic distance (path length along edges, metres) between every two nodes (jitted).

    Entries involving padding nodes are ``inf``; for an invalid graph (see :class:`Geodesics`) the
    entries between nodes of different trees are meaningless.
    """
    tree = _tree_structure(graph)
    dist = _distances_to(tree, jnp.arange(tree.mask.shape[0]))
    return jnp.where(tree.mask[:, None] & tree.mask[None, :], dist, jnp.inf)


def _graph_geodesics(graph: PaddedGraph, max_end_nodes: int, root_always_end: bool) -> Geodesics:
    tree = _tree_structure(graph)
    mask, depth, degree = tree.mask, tree.depth, tree.degree
    m = mask.shape[0]
    index = jnp.arange(m, dtype=jnp.int32)
    is_end = mask & (degree == 1)
    if root_always_end:
        is_end = is_end | ((index == 0) & mask)
    num_end = jnp.sum(is_end).astype(jnp.int32)

    # Terminal branch: from the end node up to its nearest branching ancestor (degree >= 3) or the
    # root; for the root, down to its nearest branching node. Used only with too many end nodes.
    is_branch = mask & ((degree >= 3) | (index == 0))
    branch_depth = depth[_nearest_marked(tree.parent, is_branch)]  # an end node is not a branch node
    root_branch = jnp.min(jnp.where(mask & (degree >= 3), depth, jnp.inf))
    branch_length = jnp.where(index == 0, jnp.where(jnp.isfinite(root_branch), root_branch, jnp.max(depth)),
                              depth - branch_depth)
    branch_length = jnp.where(is_end, branch_length, 0.0)

    n = max_end_nodes
    priority = jnp.where(is_end, jnp.where(index == 0, jnp.inf, branch_length), -jnp.inf)
    # top_k keeps the lower index first among equals, as a stable sort does; XLA CPU sorts are slow.
    kept = jax.lax.top_k(priority, min(n, m))[1].astype(jnp.int32)
    kept_mask = is_end[kept]
    key = jnp.where(kept_mask, depth[kept], jnp.inf)
    order = jnp.argsort(key, stable=True)
    ends = kept[order]
    end_mask = kept_mask[order]
    if ends.shape[0] < n:  # fewer padded nodes than end-node slots
        pad = n - ends.shape[0]
        ends = jnp.concatenate([ends, jnp.zeros(pad, jnp.int32)])
        end_mask = jnp.concatenate([end_mask, jnp.zeros(pad, bool)])
    safe_ends = jnp.where(end_mask, ends, 0)
    node_to_end = _distances_to(tree, safe_ends)
    node_to_end = jnp.where(mask[:, None] & end_mask[None, :], node_to_end, 0.0)
    end_matrix = jnp.where(end_mask[:, None], node_to_end[safe_ends], 0.0)
    return Geodesics(
        depth=depth, ancestors=tree.ancestors, end_nodes=jnp.where(end_mask, ends, -1).astype(jnp.int32),
        end_mask=end_mask, count=jnp.sum(end_mask).astype(jnp.int32), num_end_nodes=num_end,
        node_to_end=node_to_end, end_matrix=end_matrix, branch_length=branch_length, valid=tree.valid,
    )


_graph_geodesics_jit = jax.jit(_graph_geodesics, static_argnames=("max_end_nodes", "root_always_end"))


def _check_graph(graph) -> PaddedGraph:
    if not isinstance(graph, PaddedGraph):
        raise InputError(f"graph: expected a jaxskel.graph.PaddedGraph, got {type(graph).__name__}")
    m = np.shape(graph.parent)[0] if np.ndim(graph.parent) == 1 else None
    if m is None or m == 0 or np.shape(graph.positions) != (m, 3) or np.shape(graph.mask) != (m,):
        raise InputError(
            f"graph: expected positions (M,3), parent (M,), mask (M,) with M >= 1, got positions "
            f"{describe_array(graph.positions)}, parent {describe_array(graph.parent)}, mask {describe_array(graph.mask)}"
        )
    return graph


def graph_geodesics(graph: PaddedGraph, max_end_nodes: int = 16, root_always_end: bool = True) -> Geodesics:
    """Depths, end nodes sorted by distance to the root, node-to-end distances and ``D`` (jitted).

    End nodes are the real nodes of degree 1; with ``root_always_end`` (default True) the root is one
    whatever its degree, because the paper takes the seed as the head (§3.1) and a spurious bump at
    the crown must not take the head away. ``max_end_nodes`` (static, default 16) pads the end-node
    arrays; when the graph has more, the ones with the longest terminal branches are kept.
    """
    _check_graph(graph)
    if int(max_end_nodes) < 1:
        raise InputError(f"max_end_nodes: expected a positive integer, got {max_end_nodes}")
    return _graph_geodesics_jit(graph, int(max_end_nodes), bool(root_always_end))


# ------------------------------------------------------------------------------------------------
# The template graph G'


class TemplateDescriptors(NamedTuple):
    """The template graph G' of a :class:`~jaxskel.skeleton.Template` (a pytree of float32 arrays).

    ``distances`` (5, 5): geodesic distances between :data:`END_JOINTS` (in that order, metres).
    ``order`` (5,): END_JOINTS indices in ascending distance to the Head (the sort of §3.2).
    ``rows`` (5, 5): row ``j`` = the DTW sequence of joint ``END_JOINTS[j]``: its distances to the end
    joints taken in ``order`` (so ``D'`` of eq. 1 is ``rows[order]``). ``interior`` (2, 5): F_G'(Neck)
    and F_G'(Pelvis) of eq. 5 (distances to the END_JOINTS). For the left/right rule (metres, see
    :func:`interior_and_sides`): ``shoulder_offset`` Neck-to-shoulder and ``hip_offset``
    Pelvis-to-hip bone lengths; ``leg_marks`` (3,) the distances up a foot branch from its end node
    to the ankle, knee and hip (foot length, knee-to-foot, hip-to-foot).
    """

    distances: Float[Array, "5 5"]
    order: Int[Array, "5"]
    rows: Float[Array, "5 5"]
    interior: Float[Array, "2 5"]
    shoulder_offset: Float[Array, ""]
    hip_offset: Float[Array, ""]
    leg_marks: Float[Array, "3"]


# Ankle to toe tip along a foot's centre line, as a fraction of stature (the foot is ~15 % of
# stature from heel to toe; the ankle sits about a quarter of that in front of the heel).
FOOT_LENGTH_PER_STATURE = 0.11


#: How :func:`template_descriptors` measures D' between the template's end joints.
TEMPLATE_PATHS = ("straight", "bones")


# Each end joint hangs from an anchor on the torso by its own chain (the Head is its own anchor): a
# hand from its shoulder (upper arm + forearm), a foot from its hip (thigh + shin).
_ANCHOR = {"Head": "Head", "HandL": "ShoulderL", "HandR": "ShoulderR", "FootL": "HipL", "FootR": "HipR"}


def _template_distances(template: Template, paths: str, sources) -> np.ndarray:
    """(len(sources), 5) distances from the joints ``sources`` to the END_JOINTS along the template:
    bone paths, or (``"straight"``) each end joint's own chain plus the straight line of the rest
    pose from its anchor to the source's anchor (a source that is no end joint is its own anchor)."""
    geo = template.geodesic_distances()
    ends = [JOINT_INDEX[j] for j in END_JOINTS]
    if paths == "bones":
        return geo[np.ix_([JOINT_INDEX[j] for j in sources], ends)]
    rest = template.rest_positions
    chain = {joint: float(geo[JOINT_INDEX[joint], JOINT_INDEX[_ANCHOR[joint]]]) for joint in END_JOINTS}
    out = np.zeros((len(sources), len(END_JOINTS)))
    for i, a in enumerate(sources):
        for k, b in enumerate(END_JOINTS):
            if a != b:
                gap = np.linalg.norm(rest[JOINT_INDEX[_ANCHOR.get(a, a)]] - rest[JOINT_INDEX[_ANCHOR[b]]])
                out[i, k] = chain.get(a, 0.0) + gap + chain[b]
    return out


def template_descriptors(
    template: Template,
    head_offset: float = 0.0,
    hand_offset: float = 0.0,
    foot_offset: float = 0.0,
    foot_length: float | None = None,
    paths: str = "straight",
) -> TemplateDescriptors:
    """G' of eqs. 1 and 5 for ``template``: D' between the END_JOINTS, F_G'(Neck), F_G'(Pelvis).

    ``paths`` ("straight", default; or "bones"): how D' measures the distance between two end
    joints. ``"bones"`` is the paper's template graph: the path along the template's bones (e.g.
    hand - elbow - shoulder - neck - shoulder - elbow - hand). ``"straight"`` follows the limbs'
    bones (shoulder - elbow - hand, hip - knee - foot) but crosses the torso in a straight line
    between the limbs' anchors (Head, shoulders, hips) of the rest pose, as a scooped voxel graph
    does: its centre line runs from the crown straight down the trunk and the arms and legs leave it
    where the volume splits, never through a neck or pelvis joint off to the side. Measured on
    scooped CMU hulls (every 100th frame of the nine Table 1 sequences), ``"bones"`` makes the
    graph's head-hand distances 21-25 cm and its foot-foot distance 17 cm shorter than D' (median);
    ``"straight"`` brings head-hand to within 4 cm and foot-foot to 6 cm. (Distances involving a
    hand remain shorter in most frames: an arm held against the body merges with it and the graph
    cuts across; no template can model that.) F_G'(Neck) and F_G'(Pelvis) of eq. 5 are measured the
    same way (the neck or pelvis joint to each end joint's anchor, straight, then its chain).

    ``head_offset``, ``hand_offset``, ``foot_offset`` (metres, default 0): how far the graph's end
    nodes lie beyond the template's Head, hand and foot joints along the body, added to every
    geodesic distance from those joints. Use them when the joints are not where a voxel graph ends:
    e.g. a Head joint at the centre of the head while the graph's root is the crown, or a straight
    knee-to-toe bone while the graph bends at the ankle. ``foot_length`` (metres; default
    ``FOOT_LENGTH_PER_STATURE`` x the mean Head-to-foot distance): ankle to the foot's end node along
    the graph, for the left/right rule (see :func:`interior_and_sides`); it need not be exact.
    """
    if not isinstance(template, Template):
        raise InputError(f"template: expected a jaxskel.skeleton.Template, got {type(template).__name__}")
    if paths not in TEMPLATE_PATHS:
        raise InputError(f"paths: expected one of {TEMPLATE_PATHS}, got {paths!r}")
    offsets = np.array([head_offset, hand_offset, hand_offset, foot_offset, foot_offset], dtype=np.float64)
    if not np.all(np.isfinite(offsets)):
        raise InputError(f"head_offset, hand_offset, foot_offset: expected finite lengths, got {offsets[[0, 1, 3]]}")
    geo = template.geodesic_distances()
    ends = [JOINT_INDEX[j] for j in END_JOINTS]
    distances = _template_distances(template, paths, END_JOINTS) + (offsets[:, None] + offsets[None, :]) * (1.0 - np.eye(len(ends)))
    if np.any(distances < 0):
        raise InputError(f"head_offset, hand_offset, foot_offset: the offsets {offsets[[0, 1, 3]]} make distances negative")
    order = np.argsort(distances[0], kind="stable")  # row 0 is the Head
    interior = _template_distances(template, paths, ("Neck", "Pelvis")) + offsets[None, :]

    def bone(a, b):
        return float(geo[JOINT_INDEX[a], JOINT_INDEX[b]])

    bone_paths = geo[np.ix_(ends, ends)] + (offsets[:, None] + offsets[None, :]) * (1.0 - np.eye(len(ends)))
    stature = 0.5 * (bone_paths[0, 3] + bone_paths[0, 4])
    if foot_length is None:
        foot_length = FOOT_LENGTH_PER_STATURE * stature
    knee_to_foot = 0.5 * (bone("KneeL", "FootL") + bone("KneeR", "FootR")) + foot_offset
    if not (np.isfinite(foot_length) and 0 < foot_length < knee_to_foot):
        raise InputError(f"foot_length: expected a positive length in metres below the knee-to-foot length {knee_to_foot:.3f}, got {foot_length}")
    f32 = functools.partial(jnp.asarray, dtype=jnp.float32)
    return TemplateDescriptors(
        distances=f32(distances), order=jnp.asarray(order, jnp.int32), rows=f32(distances[:, order]),
        interior=f32(interior),
        shoulder_offset=f32(0.5 * (bone("Neck", "ShoulderL") + bone("Neck", "ShoulderR"))),
        hip_offset=f32(0.5 * (bone("Pelvis", "HipL") + bone("Pelvis", "HipR"))),
        leg_marks=f32([foot_length, knee_to_foot, knee_to_foot + bone("HipL", "KneeL") / 2 + bone("HipR", "KneeR") / 2]),
    )


# ------------------------------------------------------------------------------------------------
# The cost matrix C (eq. 4)


def _cost_matrices(matrices, count, rows, cost, cost_param, gamma):
    """C of eq. 4 for a batch: ``matrices`` (K, N, N) against the template ``rows`` (K, 5, 5)."""
    cost_fn = resolve_cost(cost)
    matrices = jnp.asarray(matrices, jnp.float32)
    count = jnp.asarray(count, jnp.int32)
    cost_param = jnp.asarray(cost_param, jnp.float32)
    gamma = None if gamma is None else jnp.asarray(gamma, jnp.float32)
    # local[a, b, k, i, j] = c(D_k[i, a], D'_k[j, b]): row i of D warped against template row j.
    graph_rows = jnp.transpose(matrices, (2, 0, 1))[:, None, :, :, None]
    template_rows = jnp.transpose(rows, (2, 0, 1))[None, :, :, None, :]
    local = cost_fn(graph_rows, template_rows, cost_param)
    costs = _dtw_table(local, gamma)[count, -1]  # W(count, 5): the whole template row is matched
    real = jnp.arange(matrices.shape[1]) < count
    return jnp.where(real[None, :, None], costs, jnp.inf)


def _cost_matrix(end_matrix, count, rows, cost, cost_param, gamma):
    return _cost_matrices(jnp.asarray(end_matrix, jnp.float32)[None], count, rows[None], cost, cost_param, gamma)[0]


_cost_matrix_jit = jax.jit(_cost_matrix, static_argnames=("cost",))


def cost_matrix(
    end_matrix: Float[ArrayLike, "N N"],
    count: int | Int[ArrayLike, ""],
    template: TemplateDescriptors,
    cost: str | Callable = "abs",
    cost_param: float | Float[ArrayLike, ""] = 0.05,
    gamma: float | Float[ArrayLike, ""] | None = None,
) -> Float[Array, "N 5"]:
    """C of eq. 4 (jitted, all pairs in one vectorised call): ``C[i, j] = mc(D_i, D'_j)``.

    Row ``i`` of ``end_matrix`` (``D``, its first ``count`` entries) is warped against the template
    row of ``END_JOINTS[j]`` (columns in END_JOINTS order). Rows past ``count`` are ``inf``. ``cost``,
    ``cost_param`` and ``gamma`` as in :func:`dtw_cost`.
    """
    resolve_cost(cost)
    return _cost_matrix_jit(end_matrix, count, template.rows, cost, cost_param, gamma)


def _null_costs(rows, cost, cost_param):
    """Per template joint: the summed local cost of its row against zeros (the rejection scale)."""
    cost_fn = resolve_cost(cost)
    return jnp.sum(cost_fn(rows, jnp.zeros_like(rows), cost_param), axis=1)


# The graph-to-template scale of ``normalize_scale`` is kept within these bounds, so that a graph
# without feet (its farthest end node then a hand) is not shrunk to nonsense.
SCALE_BOUNDS = (0.75, 1.33)


def graph_scale(geodesics: Geodesics, template: TemplateDescriptors) -> Float[Array, ""]:
    """How much larger the graph is than the template: the farthest end node's distance to the
    root over the template's Head-to-foot distance, clipped to :data:`SCALE_BOUNDS`.

    Geodesic lengths do not change with the pose, but a jagged graph is longer than the skeleton
    it follows (by ~5 % for 5 mm of node noise every 3 cm) and a subject's template is only roughly
    right; one factor corrects both.
    """
    return _scale_from(geodesics.depth[jnp.maximum(geodesics.end_nodes, 0)], geodesics.end_mask, template)


def _scale_from(reach, mask, template: TemplateDescriptors):
    """The scale of :func:`graph_scale` from the distances ``reach`` (N,) of the end nodes (``mask``)
    to the node taken for the head."""
    farthest = jnp.max(jnp.where(mask, reach, 0.0))
    ratio = farthest / jnp.maximum(jnp.max(template.rows[0]), 1e-6)
    return jnp.clip(jnp.where(farthest > 0, ratio, 1.0), *SCALE_BOUNDS).astype(jnp.float32)


def scale_template(template: TemplateDescriptors, scale) -> TemplateDescriptors:
    """The template with every length multiplied by ``scale``."""
    return template._replace(
        distances=template.distances * scale, rows=template.rows * scale, interior=template.interior * scale,
        shoulder_offset=template.shoulder_offset * scale, hip_offset=template.hip_offset * scale,
        leg_marks=template.leg_marks * scale,
    )


def _hypotheses(geo: Geodesics, head_candidates: int):
    """The end-node orders of the head hypotheses: for each of the first ``K = head_candidates``
    end-node slots (the root and the end nodes nearest it along the graph), the slots in ascending
    distance to it, and ``D`` of eq. 1 with its rows and columns in that order: (K, N), (K, N, N).

    Hypothesis 0 is the root with the order of :func:`graph_geodesics` (ascending depth), so one
    candidate is exactly the paper's sort. Padding slots stay last.
    """
    n = geo.end_matrix.shape[0]
    k = min(head_candidates, n)
    slots = jnp.arange(n, dtype=jnp.int32)
    key = jnp.where(geo.end_mask[None, :], geo.end_matrix[:k], jnp.inf)  # (K, N)
    order = jnp.argsort(key, axis=1, stable=True).astype(jnp.int32)
    order = jnp.where(jnp.arange(k)[:, None] == 0, slots[None, :], order)
    matrices = geo.end_matrix[order[:, :, None], order[:, None, :]]  # (K, N, N)
    return order, matrices


def _stage_one(graph, template, max_end_nodes, root_always_end, normalize_scale, cost, cost_param, gamma,
               head_candidates=1):
    geo = _graph_geodesics(graph, max_end_nodes, root_always_end)
    order, matrices = _hypotheses(geo, head_candidates)
    n_hyp = order.shape[0]
    if normalize_scale:
        # Each hypothesis takes its own reference for the head: its farthest end node is a foot.
        scales = jax.vmap(lambda d: _scale_from(d[0], geo.end_mask, template))(matrices)
    else:
        scales = jnp.ones(n_hyp, jnp.float32)
    # The head is chosen on raw lengths: a scale fitted to each reference would flatter the wrong
    # ones (with a raised hand as the reference the template grows to fit it). The resized C of the
    # root's hypothesis, the usual winner, comes along (batch entry K); another's needs _rescaled.
    batch, factors = matrices, jnp.ones(n_hyp, jnp.float32)
    if normalize_scale:
        batch, factors = jnp.concatenate([matrices, matrices[:1]]), jnp.concatenate([factors, scales[:1]])

    rows = template.rows[None] * factors[:, None, None]
    costs = _cost_matrices(batch, geo.count, rows, cost, cost_param, gamma)
    null = jax.vmap(lambda r: _null_costs(r, cost, cost_param))(rows)
    # Back to slot order: row s of C is end node end_nodes[s] whatever the hypothesis. Infinite
    # costs travel as NaN: a soft-DTW cost may be negative, so no negative sentinel will do.
    order_all = jnp.concatenate([order, order[:1]]) if normalize_scale else order
    costs = jnp.zeros_like(costs).at[jnp.arange(costs.shape[0])[:, None], order_all].set(costs)
    # One array for the host: C per hypothesis (and resized for the root), the null costs (raw, and
    # resized), count, all end nodes, validity, the scales, the end nodes, their depths, the
    # template's head distances, D, the hypotheses' orders.
    packed = jnp.concatenate([
        jnp.where(jnp.isfinite(costs), costs, jnp.nan).ravel(), null[0], null[-1],
        jnp.stack([geo.count, geo.num_end_nodes, geo.valid.astype(jnp.int32)]).astype(jnp.float32),
        scales.astype(jnp.float32), geo.end_nodes.astype(jnp.float32),
        jnp.where(geo.end_mask, geo.depth[jnp.maximum(geo.end_nodes, 0)], 0.0),
        template.distances[0], geo.end_matrix.ravel(), order.astype(jnp.float32).ravel(),
    ])
    # The graph's positions and mask come back as device arrays for stage three (cheaper than
    # copying the host's arrays again).
    return geo, (jnp.asarray(graph.positions, jnp.float32), jnp.asarray(graph.mask, bool)), packed


_stage_one_jit = jax.jit(_stage_one, static_argnames=("max_end_nodes", "root_always_end", "normalize_scale", "cost",
                                                      "head_candidates"))


def _rescaled(matrix, count, rows, scale, cost, cost_param, gamma):
    """C (rows in ``matrix``'s order) and the null costs for the template resized by ``scale``."""
    rows = rows * scale
    costs = _cost_matrix(matrix, count, rows, cost, cost_param, gamma)
    return jnp.concatenate([jnp.where(jnp.isfinite(costs), costs, jnp.nan).ravel(), _null_costs(rows, cost, cost_param)])


_rescaled_jit = jax.jit(_rescaled, static_argnames=("cost",))


# ------------------------------------------------------------------------------------------------
# Assignment (SciPy, outside jit)


def _hungarian(costs: np.ndarray, count: int, head_row: int | None) -> tuple[np.ndarray, float]:
    """Eq. 4's assignment of the first ``count`` rows to the END_JOINTS (``head_row``, if given, is the
    Head's); returns the row per joint (-1 where none) and the summed cost of the matches."""
    n_joints = costs.shape[1]
    assign = np.full(n_joints, -1, dtype=np.int64)
    if count <= 0:
        return assign, 0.0
    # A handful of rows: Python lists and one SciPy call cost less than NumPy's per-call overhead
    # on arrays this small (this runs once per head hypothesis of every frame).
    total = 0.0
    if head_row is not None and 0 <= head_row < count:
        assign[0] = head_row
        total = float(costs[head_row, 0])
        rows_free = [r for r in range(count) if r != head_row]
        first_col = 1
    else:
        rows_free = list(range(count))
        first_col = 0
    if rows_free:
        block = costs[rows_free, first_col:]
        finite = np.isfinite(block)
        if not finite.all():
            block = np.where(finite, block, 1e30)
        rows, cols = linear_sum_assignment(block)
        for r, c in zip(rows.tolist(), cols.tolist()):
            assign[c + first_col] = rows_free[r]
            total += float(costs[rows_free[r], c + first_col])
    return assign, total


def _reject(costs, assign, null_costs, reject_ratio, end_depths, head_distances, reject_depth, keep_head):
    """The rejection rule of :func:`assign_end_nodes` applied to ``assign`` in place; returns ``rejected``."""
    rejected = np.zeros(assign.shape[0], dtype=bool)
    cost_limit = None
    if reject_ratio is not None and null_costs is not None:
        cost_limit = reject_ratio * np.asarray(null_costs, dtype=np.float64)
    check_depth = reject_depth is not None and end_depths is not None and head_distances is not None
    for col in range(1 if keep_head else 0, assign.shape[0]):
        row = assign[col]
        if row < 0:
            continue
        bad = cost_limit is not None and not costs[row, col] <= cost_limit[col]
        if check_depth and col > 0:
            expected = float(head_distances[col])
            bad = bad or not abs(float(end_depths[row]) - expected) <= reject_depth * expected
        if bad:
            assign[col] = -1
            rejected[col] = True
    return rejected


def assign_end_nodes(
    costs: Float[np.ndarray, "N 5"],
    count: int,
    null_costs: Float[np.ndarray, "5"] | None = None,
    reject_ratio: float | None = None,
    head_row: int | None = None,
    end_depths: Float[np.ndarray, "N"] | None = None,
    head_distances: Float[np.ndarray, "5"] | None = None,
    reject_depth: float | None = None,
) -> tuple[Int[np.ndarray, "5"], Bool[np.ndarray, "5"]]:
    """Hungarian assignment of the first ``count`` rows of ``costs`` to the five END_JOINTS.

    Returns ``assign`` (5,): for each END_JOINT, the row (end-node slot) it got, -1 when none; and
    ``rejected`` (5,): which joints lost their match to the rejection rule. Rows not assigned are the
    spurious end nodes. ``head_row``: a row known to be the head (see ``MatchOptions.head_is_root``);
    the other rows are then assigned to the four limbs only.

    Rejection rule (a known head is never rejected), a match of row ``i`` to joint ``j`` is dropped
    when either test fails:

    - cost: ``C[i, j] > reject_ratio * null_costs[j]``, where ``null_costs[j]`` is the cost of joint
      ``j``'s template row against a row of zeros (a graph collapsed to a point): it scales with the
      subject and is in the units of the local cost;
    - reach (limbs only): ``|end_depths[i] - head_distances[j]| > reject_depth * head_distances[j]``:
      the end node is not about as far from the head (along the graph; ``end_depths`` are distances
      from the head's end node) as the joint is in the template, e.g. a stub at the shoulder
      standing in for an arm held against the body.

    Each test is off when its parameter (or its data) is None.
    """
    costs = np.asarray(costs, dtype=np.float64)
    count = int(count)
    known_head = head_row is not None and 0 <= head_row < count
    assign, _ = _hungarian(costs, count, head_row if known_head else None)
    rejected = _reject(costs, assign, null_costs, reject_ratio, end_depths, head_distances, reject_depth, known_head)
    return assign, rejected


def choose_head(totals: Float[np.ndarray, "K"], switch_ratio: float | None, root_is_head: bool = True) -> int:
    """Which head hypothesis to keep from the summed match costs ``totals`` (hypothesis 0 = the root).

    The root stays the head unless another hypothesis costs less than ``switch_ratio`` times the
    root's (then the cheapest such one wins); ``switch_ratio`` None (or 1) keeps the cheapest outright.
    ``root_is_head`` False (the root is known to be no head): the cheapest other hypothesis wins, and
    the root only when there is no other. NaN totals (hypotheses that do not exist) never win.
    """
    totals = np.asarray(totals, dtype=np.float64)
    if not root_is_head:
        others = np.where(np.isfinite(totals[1:]), totals[1:], np.inf)
        return 1 + int(np.argmin(others)) if np.isfinite(others).any() else 0
    best = 0
    ratio = 1.0 if switch_ratio is None else float(switch_ratio)
    for k in range(1, totals.shape[0]):
        if totals[k] < ratio * totals[0] and totals[k] < totals[best]:
            best = k
    return best


# ------------------------------------------------------------------------------------------------
# Neck, pelvis (eqs. 5-6) and left/right


_HEAD, _HAND_L, _HAND_R, _FOOT_L, _FOOT_R = range(5)


def _argmin(x, axis):
    """jnp.argmin (the first index of the minimum) as two plain reductions: XLA CPU runs the
    variadic (value, index) reduction of argmin several times slower. A NaN counts as the minimum.

    Only for ``x`` made of single-rounding ops (gathers, +, -, abs): XLA may compute ``x`` once per
    fusion, and products that it contracts into multiply-adds in one fusion but not in another
    would differ in their last bit between the two reductions (eq. 6's squared distances do)."""
    x = jnp.where(jnp.isnan(x), -jnp.inf, x)
    index = jax.lax.broadcasted_iota(jnp.int32, x.shape, axis % x.ndim)
    return jnp.min(jnp.where(x == jnp.min(x, axis=axis, keepdims=True), index, x.shape[axis]), axis=axis)


def _argmax(x, axis):
    """jnp.argmax as :func:`_argmin` does it."""
    return _argmin(jnp.where(jnp.isnan(x), -jnp.inf, -x), axis)


class _RootedAt(NamedTuple):
    """The tree seen from another node, the head, as its root: depths for all nodes, ancestor sets
    for a few (see :meth:`rows`). On a tree, ``k`` lies on the path from ``v`` to the head when it is
    an ancestor (from node 0) of exactly one of them, or their lowest common ancestor."""

    ancestors: Array  # (M, M) ancestor sets from node 0
    above: Array  # (M,) ancestors[head]
    depth0: Array  # (M,) depth from node 0
    depth: Array  # (M,) gd(v, head)

    def rows(self, v):
        """Ancestor sets (..., M) of the nodes ``v`` (...,) with the head as the root."""
        a = self.ancestors[v]
        lead = (1,) * (a.ndim - 1) + (-1,)  # explicit broadcasting (no implicit rank promotion)
        above = self.above.reshape(lead)
        lca = _argmax(jnp.where(a & above, self.depth0.reshape(lead), -1.0), axis=-1)
        return (a ^ above) | (jnp.arange(a.shape[-1]).reshape(lead) == lca[..., None])


def _rooted_at(geo: Geodesics, mask, head_slot) -> _RootedAt:
    """The tree rooted at the end node of slot ``head_slot`` (node 0 when it is -1). Its distances
    are a column of ``node_to_end``: nothing is recomputed for all nodes but one (M,) vector."""
    has = head_slot >= 0
    slot = jnp.maximum(head_slot, 0)
    head = jnp.where(has, geo.end_nodes[slot], 0)
    depth = jnp.where(mask, jnp.where(has, geo.node_to_end[:, slot], geo.depth), 0.0)
    return _RootedAt(geo.ancestors, geo.ancestors[jnp.maximum(head, 0)], geo.depth, depth)


def _interior_nodes(geo: Geodesics, mask, assign, interior, tree: _RootedAt, hands: bool = True):
    """Eq. 6: the nodes whose descriptor F_G(v) (eq. 5) is nearest F_G'(Neck), F_G'(Pelvis).

    Joints without a node are left out of the descriptor (both sides of the difference); so are the
    hands when ``hands`` is False and a foot is labelled (see ``MatchOptions.interior_hands``). The
    candidates are the nodes on the paths from the head (``tree``'s root) to the labelled end nodes (all real nodes
    when none is labelled): a node on a spurious branch has every distance larger than where the
    branch leaves the body, which eq. 6 can prefer when the template's distances are larger than
    the graph's, but a neck or pelvis is never there.
    """
    present = assign >= 0
    columns = jnp.maximum(assign, 0)
    if not hands:
        feet = present[_FOOT_L] | present[_FOOT_R]
        present = present & ~(feet & (jnp.arange(present.shape[0]) >= _HAND_L) & (jnp.arange(present.shape[0]) <= _HAND_R))
    descriptor = geo.node_to_end[:, columns]  # (M, 5)
    weight = present.astype(jnp.float32)
    diff = descriptor[:, None, :] - interior[None, :, :]  # (M, 2, 5)
    score = jnp.sum(diff**2 * weight[None, None, :], axis=-1)
    ends = geo.end_nodes[columns]
    on_paths = jnp.any(tree.rows(jnp.maximum(ends, 0)) & present[:, None], axis=0)
    candidate = mask & jnp.where(jnp.any(present), on_paths, True)
    score = jnp.where(candidate[:, None], score, jnp.inf)
    best = jnp.argmin(score, axis=0).astype(jnp.int32)  # not _argmin: the score has products
    return best[0], best[1]


def _unit(v, eps=1e-9):
    norm = jnp.linalg.norm(v)
    return jnp.where(norm > eps, v / jnp.maximum(norm, eps), jnp.zeros_like(v)), norm


def _limb_points(tree: _RootedAt, nodes, references, offsets):
    """For each limb end ``nodes[k]``: the node ``offsets[k]`` down its own branch from where its
    path from the head meets that of ``references[k]`` (their lowest common ancestor), or the end
    itself when that branch is shorter. With the other limb of the pair as reference this is near
    the shoulder (arms) or hip (legs), wherever the graph's branch node lies."""
    depth = tree.depth
    own = tree.rows(nodes)  # (K, M)
    top = _argmax(jnp.where(own & tree.rows(references), depth[None, :], -1.0), axis=1)
    on_path = own & ~tree.rows(top)
    score = jnp.where(on_path, jnp.abs(depth[None, :] - depth[top][:, None] - offsets[:, None]), jnp.inf)
    return jnp.where(jnp.any(on_path, axis=1), _argmin(score, axis=1), nodes), top


def _swap(assign, first, second, do):
    a, b = assign[first], assign[second]
    return assign.at[first].set(jnp.where(do, b, a)).at[second].set(jnp.where(do, a, b))


def _stage_three(graph, geo: Geodesics, template: TemplateDescriptors, scale, assign, left_right: bool, arm_axis: str,
                 arm_anchor: str = "torso", interior_hands: bool = False):
    template = scale_template(template, scale)
    positions = jnp.asarray(graph.positions, jnp.float32)
    mask = jnp.asarray(graph.mask, bool)
    assign = jnp.asarray(assign, jnp.int32)
    # Everything below measures along paths from the labelled head, which is not the root when a
    # raised hand was the highest voxel.
    tree = _rooted_at(geo, mask, assign[_HEAD])
    depth = tree.depth
    neck, pelvis = _interior_nodes(geo, mask, assign, template.interior, tree, interior_hands)
    margins = jnp.zeros(2, jnp.float32)
    swaps = jnp.zeros(2, bool)
    left = jnp.zeros(3, jnp.float32)
    if left_right:
        present = assign >= 0
        node = jnp.where(present, geo.end_nodes[jnp.maximum(assign, 0)], 0)
        # The body's left from the legs' own hinges: a knee only bends backwards and a foot points
        # forwards from the shin, so (foot + thigh) x shin points to the subject's left whatever the
        # facing, lean or leg pose (z up, right-handed). Ankle, knee and hip are the nodes at the
        # template's distances up each foot branch; where exactly the ankle is hardly matters, since
        # moving it along the shin or the foot changes the cross product to second order only.
        feet = node[jnp.array([_FOOT_L, _FOOT_R])]
        target = depth[feet][:, None] - template.leg_marks[None, :]  # (2, 3)
        score = jnp.abs(depth[None, None, :] - target[:, :, None])  # (2, 3, M)
        feet_paths = tree.rows(feet)  # (2, M)
        marks = _argmin(jnp.where(feet_paths[:, None, :], score, jnp.inf), axis=2)  # ankle, knee, hip
        ankle, knee, hip = positions[marks[:, 0]], positions[marks[:, 1]], positions[marks[:, 2]]
        shin = ankle - knee
        hinge = jnp.cross(positions[feet] - ankle, shin) + jnp.cross(knee - hip, shin)  # (2, 3)
        both_feet = present[_FOOT_L] & present[_FOOT_R]
        left, _ = _unit(jnp.sum(jnp.where(present[jnp.array([_FOOT_L, _FOOT_R])][:, None], hinge, 0.0), axis=0))

        # Each limb is represented by a node near its shoulder or hip: ``offsets`` down its own
        # branch from where its path meets a reference path. Legs: the partner's (they meet at the
        # crotch). Arms (``arm_anchor="torso"``): the trunk's, from the head to the crotch, so that
        # the node lies on the arm wherever the arm leaves the trunk (an arm held against the body
        # leaves it low, and the other arm's path would run down the trunk); ``"partner"``: the
        # other arm's. Without feet, the trunk ends at the pelvis node; a limb without its partner
        # is measured from the path to the pelvis and compared with that node on the midline.
        limbs = node[1:5]
        partner = jnp.array([1, 0, 3, 2])
        crotch = _argmax(jnp.where(feet_paths[0] & feet_paths[1], depth, -1.0), axis=0)
        trunk = jnp.where(both_feet, crotch, pelvis)
        torso = jnp.stack([pelvis] * 4)
        references = jnp.where(present[1:5][partner], limbs[partner], torso)
        if arm_anchor == "torso":
            references = references.at[:2].set(trunk)
        offsets = jnp.stack([template.shoulder_offset] * 2 + [template.hip_offset] * 2)
        marks, tops = _limb_points(tree, limbs, references, offsets)
        points, midline = positions[marks], positions[tops]  # (4, 3) each

        def side(first, second, axis):
            k_l, k_r = first - 1, second - 1
            p_l, p_r = present[first], present[second]
            delta = jnp.where(p_l & p_r, points[k_l] - points[k_r],
                              jnp.where(p_l, points[k_l] - midline[k_l],
                                        jnp.where(p_r, midline[k_r] - points[k_r], 0.0)))
            return jnp.dot(delta, axis, precision=_HIGHEST)

        leg_margin = side(_FOOT_L, _FOOT_R, left)
        swap_legs = leg_margin < 0
        if arm_axis == "hips":
            # The arms are judged along the decided hip axis, which turns with the torso.
            axis = points[_FOOT_L - 1] - points[_FOOT_R - 1]
            axis, axis_norm = _unit(jnp.where(swap_legs, -axis, axis))
            arm_left = jnp.where(both_feet & (axis_norm > 1e-6), axis, left)
        else:
            arm_left = left
        arm_margin = side(_HAND_L, _HAND_R, arm_left)
        swap_arms = arm_margin < 0
        assign = _swap(_swap(assign, _HAND_L, _HAND_R, swap_arms), _FOOT_L, _FOOT_R, swap_legs)
        margins = jnp.stack([arm_margin, leg_margin])
        swaps = jnp.stack([swap_arms, swap_legs])
        neck, pelvis = _interior_nodes(geo, mask, assign, template.interior, tree, interior_hands)  # with the final labels
    ends = jnp.where(assign >= 0, geo.end_nodes[jnp.maximum(assign, 0)], -1)
    nodes = jnp.concatenate([ends, jnp.stack([neck, pelvis])]).astype(jnp.int32)
    return nodes, assign, swaps, margins, left


_STAGE_THREE_STATIC = ("left_right", "arm_axis", "arm_anchor", "interior_hands")
_stage_three_jit = jax.jit(_stage_three, static_argnames=_STAGE_THREE_STATIC)


def _stage_three_packed(graph, geo, template, scale, assign, left_right, arm_axis, arm_anchor="torso",
                        interior_hands=False):
    """_stage_three with its results in one float32 array (one transfer): nodes, assign, swaps, margins, left."""
    nodes, assign, swaps, margins, left = _stage_three(graph, geo, template, scale, assign, left_right, arm_axis,
                                                       arm_anchor, interior_hands)
    return jnp.concatenate([nodes.astype(jnp.float32), assign.astype(jnp.float32), swaps.astype(jnp.float32),
                            margins.astype(jnp.float32), left.astype(jnp.float32)])


_stage_three_packed_jit = jax.jit(_stage_three_packed, static_argnames=_STAGE_THREE_STATIC)


ARM_AXES = ("feet", "hips")
ARM_ANCHORS = ("torso", "partner")


def interior_and_sides(
    graph: PaddedGraph,
    geodesics: Geodesics,
    template: TemplateDescriptors,
    assign: Int[ArrayLike, "5"],
    left_right: bool = True,
    arm_axis: str = "feet",
    arm_anchor: str = "torso",
    interior_hands: bool = False,
) -> tuple[Int[Array, "7"], Int[Array, "5"], Bool[Array, "2"], Float[Array, "2"]]:
    """Left/right and the neck and pelvis nodes (jitted). Returns ``(nodes, assign, swaps, margins)``.

    ``assign`` (5,): end-node slot (row of ``geodesics.end_nodes``) per END_JOINT from
    :func:`assign_end_nodes`. Returns ``nodes`` (7,): graph node per :data:`LABELLED_JOINTS` (-1 when
    missing); ``assign`` after the swaps; ``swaps``: (arms, legs) exchanged; ``margins``: (arms,
    legs) signed evidence in metres (positive: the Hungarian's sides were right).

    Paths and distances are measured from the labelled head's end node (the graph's root when no
    head is labelled), which need not be the root: a raised hand may be the highest voxel.

    Left/right rule (one frame, any facing direction, lean or leg pose):

    1. The subject's left ``l``, from the legs' hinges: a knee bends only backwards and a foot points
       forwards from the shin, so for each foot branch ``(foot + thigh) x shin`` points to the left
       (z up, right-handed). Ankle, knee and hip are the nodes ``leg_marks`` up the branch from the
       foot's end node; the sum over the feet present is normalised.
    2. Each leg is represented by the node ``hip_offset`` down its own branch from where it meets
       the other leg's path (the crotch): near the hip joint, wherever the graph's branch node lies.
       The leg labelled L must be farther along ``l`` than the leg labelled R; else the two are
       swapped.
    3. Each arm is represented by the node ``shoulder_offset`` down its own branch from where it
       leaves the trunk (the path from the head to the crotch; ``arm_anchor="torso"``, default) or
       meets the other arm's path (``"partner"``), and the two are compared along ``l``
       (``arm_axis="feet"``, default) or along the hip axis (left hip point minus right, after step
       2; ``"hips"``). Measured on scooped CMU hulls (every 50th frame of the Table 1 sequences,
       the 301 frames whose two hands were found, either side): the arms' sides are right in
       98.7 % of them with "torso" and "feet", 97.7 % with "partner" and "feet", 95.3 % with
       "torso" and "hips", 91.4 % with "partner" and "hips" (the earlier default): an arm held
       against the body leaves the trunk low, so the other arm's path runs down the trunk and the
       partner's branch point is no shoulder; and the hip points lie just below the crotch, close
       to the midline, so the hip axis is a poor direction. (The legs' sides: 100 % of 391.)

    A limb whose partner is missing is measured from where its path meets the path to the pelvis
    (for an arm: where it leaves the torso; for a leg: the pelvis) and compared with that node. Without
    feet there is no ``l`` and nothing is swapped. The neck and pelvis (eq. 6) are found before the
    rule (for the missing partners) and again with the final labels.
    """
    if arm_axis not in ARM_AXES:
        raise InputError(f"arm_axis: expected one of {ARM_AXES}, got {arm_axis!r}")
    if arm_anchor not in ARM_ANCHORS:
        raise InputError(f"arm_anchor: expected one of {ARM_ANCHORS}, got {arm_anchor!r}")
    return _stage_three_jit(graph, geodesics, template, 1.0, np.asarray(assign, np.int32), bool(left_right), arm_axis,
                            arm_anchor, bool(interior_hands))[:4]


# ------------------------------------------------------------------------------------------------
# The labelling


@dataclasses.dataclass(frozen=True)
class MatchOptions:
    """Parameters of :func:`label_graph` (a config's ``match`` section holds these keywords).

    ``max_end_nodes`` (12, static): end-node slots; more end nodes than this keeps those with the
    longest terminal branches (status ``too_many_end_nodes``). Scooped CMU hulls have at most 6 end
    nodes after the pipeline's pruning and at most 12 without any (the root counted; every 50th
    frame of the Table 1 sequences); the DTW work grows with the square of the slots (16 slots:
    frames ~20 % slower). ``cost`` ("abs", the paper's): local DTW cost, a name of
    :data:`LOCAL_COSTS` or a callable. ``cost_param`` (0.05 m): its parameter
    (Huber's delta). ``gamma`` (None): soft-DTW temperature, None for the paper's hard DTW.

    The head: ``head_candidates`` (3, static): the reference end nodes tried for the sort of §3.2:
    the root and the ``head_candidates - 1`` end nodes nearest it along the graph. For each, the end
    nodes are sorted by their distance to it, ``C`` (eq. 4) is computed and assigned; the summed
    cost of the five matches scores the hypothesis. The root (the highest voxel) keeps the head
    unless another candidate's sum is below ``head_switch_ratio`` (0.6) times the root's (see
    :func:`choose_head`). Why: when the arms are raised above the head a hand is the highest voxel,
    and with that hand as the reference the template fits badly; but when the root is the head, a
    hand held against the body can imitate a head almost as well, so an outright minimum would
    often pick a hand. Measured on scooped CMU hulls (every 50th frame of the Table 1 sequences,
    frames with an end node at the head): where the root was a hand (23 frames) the true head's
    hypothesis cost 0.37-0.49 times the root's (one frame 0.79); where the root was the head the
    cheapest other hypothesis cost at least 0.73 times the root's (mostly over 0.86); the
    stretch of cost in between is chosen. Without the switch (``head_candidates=1``: the paper's
    assumption that the root is the head) those 23 frames are all lost. ``min_head_fill`` (0.15):
    when the pipeline measures the hull around the root (``label_graph``'s ``root_fill``, from
    :attr:`jaxskel.scoop.ScoopResult.root_fill`) and it fills less than this share of the 10 cm
    ball there, the root is no head and the cheapest other hypothesis wins whatever the switch
    ratio. Measured on the pipeline's graphs of every 20th Table 1 frame: where the root was the
    head (894 frames) it filled 28-34 % of the ball (a crown fills 5/16 of a ball of the head's
    radius), where it was a raised hand (80 frames) 3.5-7 %; 9 of those 80 kept the hand as the
    head under the switch ratio alone. A graph with fewer than five end nodes keeps the rule out:
    one is missing, often the head itself, whose voxels the raised arms' scoops took in. (On every
    frame of 13_29's jumping jacks, the rule without this exception had 43 more left hands and 19
    fewer right hands wrong, all in frames with fewer than five end nodes.) None: off.
    ``head_is_root`` (True): the reference is the head and the Hungarian assigns the other end
    nodes to the four limbs; False lets eq. 4's assignment pick the head among all end nodes too
    (the paper's letter, with the root as the reference).

    ``reject_ratio`` (0.6): a match costing more than this fraction of the template row's cost
    against zeros is rejected; ``reject_depth`` (0.5): so is a hand or foot whose distance to the
    head differs from the template's by more than this fraction (see :func:`assign_end_nodes`);
    None disables either (on the real graphs above, right matches cost at most 0.46 of the null
    cost and a hand's distance is 0.6-1.8 times the template's). ``left_right`` (True): decide left and right (see
    :func:`interior_and_sides`); False keeps the Hungarian's arbitrary sides. ``arm_axis`` ("feet")
    and ``arm_anchor`` ("torso"): how the arms' sides are judged (see :func:`interior_and_sides`).
    ``interior_hands`` (False): eq. 5's descriptor of the neck and pelvis uses the distances to the
    labelled head and feet only (the hands too when no foot is labelled); True adds the hands, as
    the paper does. A hand held against the body shortens its paths, which drags eq. 6's argmin
    off the trunk: on scooped CMU hulls (every 50th frame of the Table 1 sequences, the 287 frames
    with all five end nodes labelled right) the neck node lies a median 3.5 cm (90th percentile
    5.7 cm) from the mocap neck without the hands and 9.7 cm (20 cm) with them; the pelvis node
    5.3 cm (9.0 cm) against 21 cm (31 cm).
    ``root_always_end`` (True): the root (top of the head) is an end node whatever its degree.
    ``normalize_scale`` (True): once the head is chosen (on raw lengths), resize the template by
    the chosen head's distance to its farthest end node over the template's head-to-foot length
    (see :func:`graph_scale`) and assign again; False compares raw lengths as the paper does.
    (Scaling each hypothesis before choosing would flatter a raised hand as the head: measured,
    it loses most of the frames where the root is a hand.)

    :data:`PAPER_OPTIONS` (with ``template_descriptors(..., paths="bones")``) is the paper's method.
    """

    max_end_nodes: int = 12
    cost: str | Callable = "abs"
    cost_param: float = 0.05
    gamma: float | None = None
    head_candidates: int = 3
    head_switch_ratio: float | None = 0.6
    min_head_fill: float | None = 0.15
    head_is_root: bool = True
    reject_ratio: float | None = 0.6
    reject_depth: float | None = 0.5
    left_right: bool = True
    arm_axis: str = "feet"
    arm_anchor: str = "torso"
    interior_hands: bool = False
    root_always_end: bool = True
    normalize_scale: bool = True

    def __post_init__(self):
        if not isinstance(self.max_end_nodes, (int, np.integer)) or self.max_end_nodes < 5:
            raise InputError(f"max_end_nodes: expected an integer >= 5, got {self.max_end_nodes!r}")
        resolve_cost(self.cost)
        if self.gamma is not None and not (self.gamma > 0):
            raise InputError(f"gamma: expected a positive temperature or None, got {self.gamma!r}")
        if (not isinstance(self.head_candidates, (int, np.integer)) or isinstance(self.head_candidates, bool)
                or not 1 <= self.head_candidates <= self.max_end_nodes):
            raise InputError(f"head_candidates: expected an integer from 1 to max_end_nodes={self.max_end_nodes}, "
                             f"got {self.head_candidates!r}")
        for name in ("reject_ratio", "reject_depth", "head_switch_ratio"):
            value = getattr(self, name)
            if value is not None and not (value > 0):
                raise InputError(f"{name}: expected a positive number or None, got {value!r}")
        if self.min_head_fill is not None and not (isinstance(self.min_head_fill, (int, float))
                                                   and not isinstance(self.min_head_fill, bool)
                                                   and 0 <= self.min_head_fill <= 1):
            raise InputError(f"min_head_fill: expected a share in [0, 1] or None, got {self.min_head_fill!r}")
        if self.arm_axis not in ARM_AXES:
            raise InputError(f"arm_axis: expected one of {ARM_AXES}, got {self.arm_axis!r}")
        if self.arm_anchor not in ARM_ANCHORS:
            raise InputError(f"arm_anchor: expected one of {ARM_ANCHORS}, got {self.arm_anchor!r}")


#: The paper's method (§3.1-3.3): the root is the reference of the sort, eq. 4's Hungarian picks
#: every label including the head, raw lengths, no rejection, eq. 5 over all five end joints. Use it with
#: ``template_descriptors(template, paths="bones")``. (Left/right, which the paper leaves to a
#: post-processing step, stays on.)
PAPER_OPTIONS = MatchOptions(head_candidates=1, min_head_fill=None, head_is_root=False, reject_ratio=None,
                             reject_depth=None, normalize_scale=False, interior_hands=True)


#: Statuses of :class:`Labels`, most severe first.
STATUSES = ("invalid_graph", "too_few_end_nodes", "too_many_end_nodes", "rejected", "ok")


@dataclasses.dataclass(frozen=True, eq=False)
class Labels:
    """The labelling of one graph.

    ``nodes`` (7,): graph node index per :data:`LABELLED_JOINTS` (Head, HandL, HandR, FootL, FootR,
    Neck, Pelvis); -1 where no node was found. ``end_nodes`` (n,): the graph's kept end nodes in
    ascending distance to the root (the rows of ``cost_matrix``). ``spurious``: the end nodes left
    unmatched or rejected. ``cost_matrix`` (n, 5): C of eq. 4, columns in END_JOINTS order.
    ``match_costs`` (5,): C of each END_JOINT's match (NaN when none). ``status``: one of
    :data:`STATUSES`: ``ok``; ``rejected`` (a match failed the rejection rule, its joint is -1);
    ``too_many_end_nodes`` (more than ``max_end_nodes``; the longest branches were used);
    ``too_few_end_nodes`` (fewer than 5, e.g. arms against the body: each end node still gets its
    best joint, the others are -1, and eq. 6 uses the joints present); ``invalid_graph`` (not one
    tree rooted at node 0: all -1). ``num_end_nodes``: all end nodes of the graph. ``swapped``:
    (arms, legs) exchanged by the left/right rule; ``side_margins`` (2,): its evidence in metres.
    ``scale``: the template-to-graph scale used (1 without ``normalize_scale``). ``head_costs``
    (K,): the summed match cost of each head hypothesis (``MatchOptions.head_candidates``; NaN
    where the graph has fewer end nodes); ``hypothesis``: the one kept (0 = the root as the
    reference); ``cost_matrix`` is that hypothesis' C. ``left_axis`` (3,): the subject's left as the
    left/right rule found it from the legs' hinges (unit vector; zeros without feet or without the
    rule), for the fit's initial torso.
    """

    nodes: Int[np.ndarray, "7"]
    end_nodes: Int[np.ndarray, "n"]
    spurious: Int[np.ndarray, "s"]
    cost_matrix: Float[np.ndarray, "n 5"]
    match_costs: Float[np.ndarray, "5"]
    status: str
    num_end_nodes: int
    swapped: tuple[bool, bool] = (False, False)
    side_margins: Float[np.ndarray, "2"] = dataclasses.field(default_factory=lambda: np.zeros(2))
    scale: float = 1.0
    head_costs: Float[np.ndarray, "k"] = dataclasses.field(default_factory=lambda: np.zeros(0))
    hypothesis: int = 0
    left_axis: Float[np.ndarray, "3"] = dataclasses.field(default_factory=lambda: np.zeros(3))

    def node(self, joint: str) -> int:
        """The graph node labelled ``joint`` (one of LABELLED_JOINTS), -1 when missing."""
        if joint not in LABELLED_JOINTS:
            raise InputError(f"joint: expected one of {LABELLED_JOINTS}, got {joint!r}")
        return int(self.nodes[LABELLED_JOINTS.index(joint)])

    def positions(self, graph: PaddedGraph) -> Float[np.ndarray, "7 3"]:
        """World positions (metres) of the seven labelled nodes; NaN rows where missing."""
        points = np.asarray(graph.positions, dtype=np.float64)[np.maximum(self.nodes, 0)]
        return np.where((self.nodes >= 0)[:, None], points, np.nan)

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def label_graph(
    graph: PaddedGraph,
    template: TemplateDescriptors | Template,
    options: MatchOptions = MatchOptions(),
    root_fill: float | None = None,
) -> Labels:
    """Label head, hands, feet, neck and pelvis of a skeletal graph (paper §3.2-3.3).

    ``graph``: the padded skeletal graph (node 0 = the top of the head). ``template``: the subject's
    :class:`TemplateDescriptors` (or a Template, converted on each call: precompute it for speed).
    ``options``: :class:`MatchOptions`. ``root_fill``: the share of the ball around the root that
    the hull fills (:attr:`jaxskel.scoop.ScoopResult.root_fill`; None or NaN: unknown); below
    ``options.min_head_fill`` the root is taken for no head. Never raises for a bad graph in a
    batch: see ``Labels.status``.
    """
    _check_graph(graph)
    if isinstance(template, Template):
        template = template_descriptors(template)
    if not isinstance(template, TemplateDescriptors):
        raise InputError(f"template: expected TemplateDescriptors or a Template, got {type(template).__name__}")
    if not isinstance(options, MatchOptions):
        raise InputError(f"options: expected MatchOptions, got {type(options).__name__}")
    # Python floats and NumPy arrays go to jit as they are (cheaper than making device arrays here).
    gamma = None if options.gamma is None else float(options.gamma)
    n_slots = options.max_end_nodes
    n_hyp = min(options.head_candidates, n_slots)
    geo, (positions, mask), packed = _stage_one_jit(
        graph, template, n_slots, options.root_always_end, options.normalize_scale, options.cost,
        float(options.cost_param), gamma, n_hyp,
    )
    packed = np.asarray(packed, dtype=np.float64)
    n_joints = len(END_JOINTS)
    n_costs = n_hyp + 1 if options.normalize_scale else n_hyp
    sizes = (n_costs * n_slots * n_joints, n_joints, n_joints, 3, n_hyp, n_slots, n_slots, n_joints, n_slots * n_slots,
             n_hyp * n_slots)
    parts, start = [], 0
    for size in sizes:  # slices: np.split costs more than the rest of this unpacking
        parts.append(packed[start:start + size])
        start += size
    costs_all, null_h, null_root, (count, num_end, valid), scales, ends_h, _, head_distances, end_matrix, orders = parts
    count, num_end, valid = int(count), int(num_end), int(valid)
    ends_h = ends_h.astype(np.int64)[:count]
    costs_all = costs_all.reshape(n_costs, n_slots, n_joints)[:, :count]
    costs_all = np.where(np.isnan(costs_all), np.inf, costs_all)
    costs_all, costs_root = costs_all[:n_hyp], costs_all[-1]
    full_matrix = end_matrix.reshape(n_slots, n_slots)
    end_matrix = full_matrix[:count, :count]
    orders = orders.reshape(n_hyp, n_slots).astype(np.int64)
    if not valid:
        return Labels(
            nodes=np.full(7, -1, dtype=np.int64), end_nodes=ends_h, spurious=ends_h, cost_matrix=costs_all[0],
            match_costs=np.full(5, np.nan), status="invalid_graph", num_end_nodes=num_end,
            head_costs=np.full(n_hyp, np.nan),
        )
    # Head hypotheses: reference k (slot k, in ascending distance to the root) heads the sort.
    totals = np.full(n_hyp, np.nan)
    assigns = []
    for k in range(min(n_hyp, count)):
        assign_k, totals[k] = _hungarian(costs_all[k], count, k if options.head_is_root else None)
        assigns.append(assign_k)
    # With fewer than five end nodes one is missing, often the head itself (raised arms pressed
    # against it): then the root keeps the head, so that the other end nodes keep their limbs.
    root_is_head = (root_fill is None or options.min_head_fill is None or not np.isfinite(root_fill)
                    or root_fill >= options.min_head_fill or count < len(END_JOINTS))
    best = choose_head(totals, options.head_switch_ratio, root_is_head) if assigns else 0
    costs_h, scale_h = costs_all[best], float(scales[best])
    if options.normalize_scale and assigns and best == 0:  # assign again with the template resized
        costs_h, null_h = costs_root, null_root
        assigns[best], _ = _hungarian(costs_h, count, best if options.head_is_root else None)
    elif options.normalize_scale and assigns:
        order = orders[best]
        packed = np.asarray(_rescaled_jit(
            full_matrix[np.ix_(order, order)].astype(np.float32), np.int32(count), template.rows, np.float32(scale_h),
            options.cost, float(options.cost_param), gamma), dtype=np.float64)
        rescaled = np.empty((n_slots, n_joints))
        rescaled[order] = packed[:n_slots * n_joints].reshape(n_slots, n_joints)
        costs_h = np.where(np.isnan(rescaled[:count]), np.inf, rescaled[:count])
        null_h = packed[n_slots * n_joints:]
        assigns[best], _ = _hungarian(costs_h, count, best if options.head_is_root else None)
    assign = assigns[best] if assigns else np.full(n_joints, -1, dtype=np.int64)
    head_slot = assign[0] if assign[0] >= 0 else 0
    from_head = end_matrix[head_slot] if count else np.zeros(0)
    rejected = _reject(costs_h, assign, null_h, options.reject_ratio, from_head, head_distances * scale_h,
                       options.reject_depth, options.head_is_root)
    # Stage three reads a few of the fields; None leaves the others out of the call (every array
    # passed costs dispatch time), and the graph's arrays go in as stage one's device copies.
    result = np.asarray(_stage_three_packed_jit(
        PaddedGraph(positions, None, mask, None),
        Geodesics(geo.depth, geo.ancestors, geo.end_nodes, None, None, None, geo.node_to_end, None, None, None),
        template, np.float32(scale_h), assign.astype(np.int32),
        options.left_right, options.arm_axis, options.arm_anchor, options.interior_hands,
    ), dtype=np.float64)
    nodes, final_assign = result[:7].astype(np.int64), result[7:12].astype(np.int64)
    swaps, margins, left_axis = result[12:14] > 0.5, result[14:16], result[16:19]
    used = np.zeros(count, dtype=bool)
    used[final_assign[final_assign >= 0]] = True
    match_costs = np.array([costs_h[r, j] if r >= 0 else np.nan for j, r in enumerate(final_assign)])
    if count < n_joints:
        status = "too_few_end_nodes"
    elif num_end > count:
        status = "too_many_end_nodes"
    elif rejected.any():
        status = "rejected"
    else:
        status = "ok"
    return Labels(
        nodes=np.asarray(nodes, dtype=np.int64), end_nodes=ends_h, spurious=ends_h[~used],
        cost_matrix=costs_h, match_costs=match_costs, status=status, num_end_nodes=num_end,
        swapped=(bool(swaps[0]), bool(swaps[1])), side_margins=np.asarray(margins, dtype=np.float64), scale=scale_h,
        head_costs=totals, hypothesis=int(best), left_axis=np.asarray(left_axis, dtype=np.float64),
    )
