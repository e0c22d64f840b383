"""Eq. 4's assignment of end nodes to the template's end joints, with the head hypotheses and the
rejection rule (paper §3.2).

The paper sorts the end nodes by their distance to the root (the highest voxel, taken for the head)
and assigns them by the Hungarian algorithm. Two additions, each switchable in
:class:`jaxskel.match.MatchOptions`:

- head hypotheses (``head_candidates``; 1 is the paper's): the root and the end nodes nearest it
  each serve as the reference of the sort, because a raised hand, not the head, is the highest
  voxel when the arms are up. :func:`head_hypotheses` computes ``D`` and ``C`` for each (jitted),
  :func:`assign_hypotheses` assigns each, :func:`choose_head` keeps one, and
  :func:`root_may_be_head` is the root-fill rule (``min_head_fill``);
- rejection (``reject_ratio``, ``reject_depth``; None is the paper's): :func:`reject` drops matches
  that cost too much or lie too far from the head.

:func:`assign_end_nodes` is the assignment and rejection of one cost matrix.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple, cast

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int
from scipy.optimize import linear_sum_assignment

from jaxskel import dtw
from jaxskel.geodesic import Geodesics, tree_geodesics
from jaxskel.graph import PaddedGraph
from jaxskel.skeleton import END_JOINTS
from jaxskel.template_graph import TemplateDescriptors, scale_from_reach

# A field the next stage does not read: None at runtime (each array passed costs dispatch time).
_UNREAD = cast(Array, None)


def _hypotheses(geo: Geodesics, head_candidates: int):
    """The end-node orders of the head hypotheses: for each of the first ``K = head_candidates``
    end-node slots (the root and the end nodes nearest it along the graph), the slots in ascending
    distance to it, and ``D`` of eq. 1 with its rows and columns in that order: (K, N), (K, N, N).

    Hypothesis 0 is the root with the order of :func:`jaxskel.geodesic.graph_geodesics` (ascending depth), so one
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


class HeadHypotheses(NamedTuple):
    """Eqs. 1-4 for each head hypothesis: what the host's assignment reads (a pytree of device
    arrays, fetched to the host in one call). ``K`` hypotheses, ``N`` end-node slots.

    ``costs`` (K, N, 5): C of eq. 4 per hypothesis, raw template lengths, rows in slot order (row
    ``s`` is end node ``end_nodes[s]`` whatever the hypothesis), ``inf`` past ``count`` and wherever
    not finite. ``resized_costs`` (N, 5): hypothesis 0's C with the template resized by
    ``scales[0]`` (the usual winner's, for ``normalize_scale``; without it, a copy of the raw C of a
    hypothesis). ``null_costs`` and ``resized_null_costs`` (5,): the rejection scale
    (:func:`jaxskel.dtw.null_costs`) of the raw and the resized template. ``scales`` (K,): each
    hypothesis' graph-to-template scale (:func:`jaxskel.template_graph.graph_scale` measured from its
    reference; 1 without ``normalize_scale``). ``orders`` (K, N): the slots in ascending distance to
    each hypothesis' reference (padding last). ``end_nodes`` (N,), ``end_matrix`` (N, N),
    ``count``, ``num_end_nodes``, ``valid``: as in :class:`~jaxskel.geodesic.Geodesics`.
    ``head_distances`` (5,): the template's distances from the Head to the END_JOINTS (raw).
    """

    costs: Float[Array, "K N 5"]
    resized_costs: Float[Array, "N 5"]
    null_costs: Float[Array, 5]
    resized_null_costs: Float[Array, 5]
    scales: Float[Array, K]
    orders: Int[Array, "K N"]
    end_nodes: Int[Array, N]
    end_matrix: Float[Array, "N N"]
    head_distances: Float[Array, 5]
    count: Int[Array, ""]  # type: ignore[assignment]  # a field named like tuple.count, on purpose
    num_end_nodes: Int[Array, ""]
    valid: Bool[Array, ""]


@functools.partial(
    jax.jit, static_argnames=("max_end_nodes", "head_candidates", "root_always_end", "normalize_scale", "cost")
)
def head_hypotheses(
    graph: PaddedGraph,
    template: TemplateDescriptors,
    max_end_nodes: int,
    head_candidates: int,
    root_always_end: bool,
    normalize_scale: bool,
    scale_bounds: tuple[float | Float[ArrayLike, ""], float | Float[ArrayLike, ""]] | Float[ArrayLike, 2],
    cost: str | Callable,
    cost_param: float | Float[ArrayLike, ""],
    gamma: float | Float[ArrayLike, ""] | None,
) -> tuple[Geodesics, PaddedGraph, HeadHypotheses]:
    """Geodesics, ``D`` and ``C`` (eqs. 1-4) of every head hypothesis of one graph (jitted).

    Hypothesis ``k`` takes end-node slot ``k`` (the root, then the end nodes nearest it along the
    graph) as the reference of §3.2's sort; hypothesis 0 is exactly the paper's sort. Its ``C`` is
    computed with the template's raw lengths: the head is chosen on raw lengths, because a scale
    fitted to each reference would flatter the wrong ones (with a raised hand as the reference the
    template grows to fit it). With ``normalize_scale`` the resized ``C`` of hypothesis 0, the usual
    winner, comes along; another winner's is :func:`resized_costs`.

    Arguments:
        graph: the padded skeletal graph (node 0 = the root).
        template: the template graph G'.
        max_end_nodes: end-node slots ``N`` (static).
        head_candidates: hypotheses ``K`` (static; at most ``N``).
        root_always_end: the root is an end node whatever its degree (static).
        normalize_scale: compute the scales and the resized C (static).
        scale_bounds: (low, high) limits of the scales (traced; two scalars or a (2,) array).
        cost, cost_param, gamma: the local cost (static), its parameter and the soft-DTW temperature
            (None: hard DTW), as in :func:`jaxskel.dtw.dtw_cost`.

    Returns:
        ``(geodesics, graph, hypotheses)``: the graph's :class:`~jaxskel.geodesic.Geodesics` and
        its positions and mask as device arrays, with only the fields that
        :func:`jaxskel.sides.interior_and_sides` reads (the others None: every result array costs
        dispatch time); and the :class:`HeadHypotheses`.
    """
    geo = tree_geodesics(graph, max_end_nodes, root_always_end)
    order, matrices = _hypotheses(geo, head_candidates)
    n_hyp = order.shape[0]
    if normalize_scale:
        # Each hypothesis takes its own reference for the head: its farthest end node is a foot.
        scales = jax.vmap(lambda d: scale_from_reach(d[0], geo.end_mask, template, scale_bounds))(matrices)
    else:
        scales = jnp.ones(n_hyp, jnp.float32)
    # Batch entry K, with normalize_scale: hypothesis 0 again, with the template resized.
    batch, factors = matrices, jnp.ones(n_hyp, jnp.float32)
    if normalize_scale:
        batch, factors = jnp.concatenate([matrices, matrices[:1]]), jnp.concatenate([factors, scales[:1]])

    rows = template.rows[None] * factors[:, None, None]
    costs = dtw.cost_matrices(batch, geo.count, rows, cost, cost_param, gamma)
    null = jax.vmap(lambda r: dtw.null_costs(r, cost, cost_param))(rows)
    # Back to slot order: row s of C is end node end_nodes[s] whatever the hypothesis.
    order_all = jnp.concatenate([order, order[:1]]) if normalize_scale else order
    costs = jnp.zeros_like(costs).at[jnp.arange(costs.shape[0])[:, None], order_all].set(costs)
    costs = jnp.where(jnp.isfinite(costs), costs, jnp.inf)
    hypotheses = HeadHypotheses(
        costs=costs[:n_hyp],
        resized_costs=costs[-1],
        null_costs=null[0],
        resized_null_costs=null[-1],
        scales=scales.astype(jnp.float32),
        orders=order,
        end_nodes=geo.end_nodes,
        end_matrix=geo.end_matrix,
        head_distances=template.distances[0],
        count=geo.count,
        num_end_nodes=geo.num_end_nodes,
        valid=geo.valid,
    )
    # The graph's positions and mask come back as device arrays for the sides stage (cheaper than
    # copying the host's arrays again).
    device_graph = PaddedGraph(
        jnp.asarray(graph.positions, jnp.float32), _UNREAD, jnp.asarray(graph.mask, bool), _UNREAD
    )
    for_sides = Geodesics(
        geo.depth, geo.ancestors, geo.end_nodes, _UNREAD, _UNREAD, _UNREAD, geo.node_to_end, _UNREAD, _UNREAD, _UNREAD
    )
    return for_sides, device_graph, hypotheses


class ResizedCosts(NamedTuple):
    """C and the rejection scale for a resized template (:func:`resized_costs`; a pytree of device
    arrays). ``costs`` (N, 5): rows in the order of the matrix given, ``inf`` past
    ``count`` and wherever not finite; ``null_costs`` (5,)."""

    costs: Float[Array, "N 5"]
    null_costs: Float[Array, 5]


@functools.partial(jax.jit, static_argnames=("cost",))
def resized_costs(
    matrix: Float[ArrayLike, "N N"],
    count: int | Int[ArrayLike, ""],
    rows: Float[ArrayLike, "5 5"],
    scale: float | Float[ArrayLike, ""],
    cost: str | Callable,
    cost_param: float | Float[ArrayLike, ""],
    gamma: float | Float[ArrayLike, ""] | None,
) -> ResizedCosts:
    """C of eq. 4 and the null costs with the template ``rows`` multiplied by ``scale`` (jitted).

    Arguments:
        matrix: ``D`` of eq. 1 in the chosen hypothesis' order (its first ``count`` rows real).
        count: real end nodes.
        rows: the template's DTW rows (``TemplateDescriptors.rows``).
        scale: the graph-to-template scale.
        cost, cost_param, gamma: as in :func:`jaxskel.dtw.dtw_cost` (``cost`` static).

    Returns:
        :class:`ResizedCosts`.
    """
    rows = cast(Array, rows * scale)  # traced: an Array
    costs = dtw.cost_matrices(jnp.asarray(matrix, jnp.float32)[None], count, rows[None], cost, cost_param, gamma)[0]
    return ResizedCosts(jnp.where(jnp.isfinite(costs), costs, jnp.inf), dtw.null_costs(rows, cost, cost_param))


def hungarian(costs: np.ndarray, count: int, head_row: int | None) -> tuple[np.ndarray, float]:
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
            block = np.where(finite, block, 1e30)  # SciPy needs finite costs: 1e30 stands for inf
        rows, cols = linear_sum_assignment(block)
        for r, c in zip(rows.tolist(), cols.tolist()):
            assign[c + first_col] = rows_free[r]
            total += float(costs[rows_free[r], c + first_col])
    return assign, total


def reject(costs, assign, null_costs, reject_ratio, end_depths, head_distances, reject_depth, keep_head):
    """The rejection rule of :func:`assign_end_nodes` applied to ``assign`` (5,) in place; returns
    ``rejected`` (5,). ``keep_head``: the head's match (column 0) is never rejected."""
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
    null_costs: Float[np.ndarray, 5] | None = None,
    reject_ratio: float | None = None,
    head_row: int | None = None,
    end_depths: Float[np.ndarray, N] | None = None,
    head_distances: Float[np.ndarray, 5] | None = None,
    reject_depth: float | None = None,
) -> tuple[Int[np.ndarray, 5], Bool[np.ndarray, 5]]:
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
    assign, _ = hungarian(costs, count, head_row if known_head else None)
    rejected = reject(costs, assign, null_costs, reject_ratio, end_depths, head_distances, reject_depth, known_head)
    return assign, rejected


def choose_head(totals: Float[np.ndarray, K], switch_ratio: float | None, root_is_head: bool | np.bool_ = True) -> int:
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


def assign_hypotheses(
    costs: Float[np.ndarray, "K n 5"], count: int, head_is_root: bool
) -> tuple[list[Int[np.ndarray, 5]], Float[np.ndarray, K]]:
    """Eq. 4's assignment for each head hypothesis (NumPy/SciPy).

    Arguments:
        costs: C per hypothesis (:attr:`HeadHypotheses.costs`, its first ``count`` rows).
        count: real end nodes; hypotheses past it do not exist.
        head_is_root: hypothesis ``k``'s reference (slot ``k``) is its head, and the other end nodes
            are assigned to the four limbs; False lets the Hungarian pick the head too.

    Returns:
        ``(assigns, totals)``: the row per END_JOINT of each existing hypothesis (see
        :func:`hungarian`), and the summed cost of each hypothesis' matches (K,; NaN where the
        hypothesis does not exist).
    """
    n_hyp = costs.shape[0]
    totals = np.full(n_hyp, np.nan)
    assigns = []
    for k in range(min(n_hyp, count)):
        assign_k, totals[k] = hungarian(costs[k], count, k if head_is_root else None)
        assigns.append(assign_k)
    return assigns, totals


def root_may_be_head(
    root_fill: float | np.floating | None, min_head_fill: float | int | None, count: int
) -> bool | np.bool_:
    """The root-fill rule: False when the hull fills less than ``min_head_fill`` of the ball around
    the root (``root_fill``, :attr:`jaxskel.scoop.ScoopResult.root_fill`): a thin root is a raised
    hand, no head (see :func:`choose_head`'s ``root_is_head``).

    True whenever the rule is off (``min_head_fill`` None), the fill unknown (None or NaN), or the
    graph has fewer than five end nodes (``count``): then one is missing, often the head itself
    (raised arms pressed against it take in its voxels), and the root keeps the head so that the
    other end nodes keep their limbs.
    """
    return (
        root_fill is None
        or min_head_fill is None
        or not np.isfinite(root_fill)
        or root_fill >= min_head_fill
        or count < len(END_JOINTS)
    )
