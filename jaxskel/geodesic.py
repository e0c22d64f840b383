"""Geodesic distances on a padded skeletal tree (paper §3.2, eq. 1), jitted with fixed shapes.

Geodesics on a tree are exact without Dijkstra: with ``S[i, k]`` true when ``k`` is ``i`` or one of
its ancestors (found by pointer jumping in ``ceil(log2 M)`` steps) and ``e[k]`` the length of the edge
from ``k`` to its parent, the path from ``i`` to ``j`` is made of the edges of the nodes that are
ancestors of exactly one of them, so ``gd(i, j) = depth[i] + depth[j] - 2 (S e) S^T [i, j]``.

:func:`geodesic_matrix` gives every pair; :func:`graph_geodesics` the end nodes sorted by their
distance to the root, their distances to every node and the matrix ``D`` of eq. 1 (:class:`Geodesics`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from jaxskel.errors import InputError, describe_array
from jaxskel.graph import PaddedGraph

_HIGHEST = jax.lax.Precision.HIGHEST  # GPUs would otherwise multiply float32 in TF32 (~1e-3 relative)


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

    depth: Float[Array, M]
    ancestors: Bool[Array, "M M"]
    end_nodes: Int[Array, N]
    end_mask: Bool[Array, N]
    count: Int[Array, ""]  # type: ignore[assignment]  # a field named like tuple.count, on purpose
    num_end_nodes: Int[Array, ""]
    node_to_end: Float[Array, "M N"]
    end_matrix: Float[Array, "N N"]
    branch_length: Float[Array, M]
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


def tree_geodesics(graph: PaddedGraph, max_end_nodes: int, root_always_end: bool) -> Geodesics:
    """:func:`graph_geodesics` without its checks and not jitted itself: its body, to be traced inside
    another jitted function (``max_end_nodes`` and ``root_always_end`` must be static there)."""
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
    branch_length = jnp.where(
        index == 0, jnp.where(jnp.isfinite(root_branch), root_branch, jnp.max(depth)), depth - branch_depth
    )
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
        depth=depth,
        ancestors=tree.ancestors,
        end_nodes=jnp.where(end_mask, ends, -1).astype(jnp.int32),
        end_mask=end_mask,
        count=jnp.sum(end_mask).astype(jnp.int32),
        num_end_nodes=num_end,
        node_to_end=node_to_end,
        end_matrix=end_matrix,
        branch_length=branch_length,
        valid=tree.valid,
    )


_graph_geodesics_jit = jax.jit(tree_geodesics, static_argnames=("max_end_nodes", "root_always_end"))


def check_graph(graph) -> PaddedGraph:
    """``graph`` itself when it is a PaddedGraph of consistent shapes (M >= 1 nodes); else InputError."""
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
    check_graph(graph)
    if int(max_end_nodes) < 1:
        raise InputError(f"max_end_nodes: expected a positive integer, got {max_end_nodes}")
    return _graph_geodesics_jit(graph, int(max_end_nodes), bool(root_always_end))
