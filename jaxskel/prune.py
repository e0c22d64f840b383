"""Pruning of the skeletal graph (paper §3.1: "a pruning step is used to remove very short branches").

:func:`prune_graph` removes end branches shorter than a threshold tied to the local body thickness,
one at a time, shortest first: the paper's pruning. Two additions change only the order in which
the short branches go, each a named step that one parameter value switches off:

- the rise on the upper body (:func:`_rise_on_upper_body`; ``rise_weight=0``: off; ``upper_body``
  only sets which junctions it counts at),
- the ends at cut loops (:func:`_cut_loop_discounts`; ``cut_weight=0``: off).

Two more bounds come with the defaults: a smallest threshold (``min_length=0``: none) and a least
number of end nodes to keep (``min_end_nodes=0``: none). With ``rise_weight=0``, ``cut_weight=0``,
``min_length=0`` and ``min_end_nodes=0`` the result is the plain paper pruning.

Also here: :func:`drop_branch` (one pruning step on a chosen end), :func:`cut_gaps` and
:func:`voxel_contacts` (the touching nodes that find cut loops) and :func:`node_pairs`.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from jaxtyping import Float, Int

from jaxskel.errors import InputError
from jaxskel.graph import SkeletalGraph
from jaxskel.grid import NEIGHBOURS_26

# Defaults of prune_graph; see its docstring for what each does.
PRUNE_FACTOR = 2.5
PRUNE_MIN_LENGTH = 0.06  # metres, 4 voxels of 15 mm
PRUNE_MIN_END_NODES = 5  # the template's end nodes: head, two hands, two feet
PRUNE_RISE_WEIGHT = 0.5
PRUNE_UPPER_BODY = 0.65
PRUNE_CUT_WEIGHT = 0.1  # metres off the rank of an end at a cut loop
PRUNE_CUT_GAP = 0.4  # metres along the graph between the two sides of a cut


def prune_graph(
    graph: SkeletalGraph,
    prune_factor: float = PRUNE_FACTOR,
    min_length: float = PRUNE_MIN_LENGTH,
    min_end_nodes: int = PRUNE_MIN_END_NODES,
    rise_weight: float = PRUNE_RISE_WEIGHT,
    upper_body: float = PRUNE_UPPER_BODY,
    cut_weight: float = PRUNE_CUT_WEIGHT,
    cut_gap: float = PRUNE_CUT_GAP,
) -> SkeletalGraph:
    """Remove short end branches, one at a time, until none is left (paper §3.1).

    An end branch runs from an end node (degree 1, not the root) up to the nearest junction, a node
    of degree >= 3; its length is the path length along the edges (metres). In steps:

    1. **The tree** (:class:`_PruneTree`): parents, edge lengths, degrees and end nodes.
    2. **The paper's threshold** (:func:`_short_thresholds`): a branch is short when

           length < max(min_length, prune_factor * radius[junction])

       i.e. shorter than ``prune_factor`` times the local body thickness at the junction (its scoop
       radius: a bump on the torso may be longer than one on an arm), never below ``min_length``.
    3. **The order** among the short branches: the rank is the branch's length (the paper's
       shortest first), plus the rise on the upper body (:func:`_rise_on_upper_body`), less a
       discount for ends at cut loops (:func:`_cut_loop_discounts`).
    4. **Removal** (:func:`_remove_short_branches`): the short branch of lowest rank goes (its
       nodes, not the junction), degrees and lengths are recomputed (a junction left with degree 2
       joins its two remaining branches into one longer branch), until no branch is short or
       ``min_end_nodes`` end nodes are left; then the graph is renumbered (:func:`_without`).

    Rules: a branch that reaches the root without meeting a junction (the root's branch, e.g. the
    head down to the shoulders, or the whole of a chain) is never pruned; the root counts as an end
    node when it has degree 1.

    The default factor: on a limb of cross-section radius R the scoop radius of a node is about
    1.5 R, so the threshold is about 3.75 R from the junction node on the axis: a branch reaching
    less than about 2.7 R out of the surface (a twin prong at a hand) is short. On the chest blob
    of tucked arms every arm branch is short and the rank, not the threshold, decides which go; the
    legs, long against a hip junction's radius, are never short.

    Args:
        graph: the graph to prune (unchanged).
        prune_factor: threshold as a multiple of the junction's radius (default 2.5).
        min_length: the smallest threshold, metres (default 0.06, four 15 mm voxels; 0: none).
        min_end_nodes: pruning never leaves fewer end nodes than this (default 5, the template's
            head, hands and feet, so that a short but real limb stays; 0: prune by length alone).
        rise_weight: weight of a branch's rise above its junction on the upper body in the removal
            order (default 0.5; 0: off, shortest first).
        upper_body: junctions higher than this fraction of the root's height above the lowest node
            rank their branches by rise as well (default 0.65, between hips and shoulders).
        cut_weight: metres taken off the rank of an end node at a cut loop (default 0.1; 0: off).
        cut_gap: an end is at a cut loop when its voxels touch a node more than this far along the
            graph (default 0.4 m).

    Returns:
        A new ``SkeletalGraph`` (``graph`` itself when nothing is removed): the remaining nodes
        renumbered in their old order (``parent[i] < i`` is kept when it held), with the voxels
        and contacts of removed nodes given to the junction they hung from.
    """
    _check_prune_params(prune_factor, min_length, min_end_nodes, rise_weight, upper_body, cut_weight, cut_gap)
    if graph.n_nodes <= 2:
        return graph
    tree = _PruneTree.of(graph)
    if tree.n_ends <= min_end_nodes:
        return graph
    threshold = _short_thresholds(graph, prune_factor, min_length)
    height, rise = _rise_on_upper_body(graph, rise_weight, upper_body)
    discount = _cut_loop_discounts(graph, tree, cut_weight, cut_gap, min_end_nodes)
    return _remove_short_branches(graph, tree, threshold, height, rise, discount, min_end_nodes)


def _check_prune_params(prune_factor, min_length, min_end_nodes, rise_weight, upper_body, cut_weight, cut_gap):
    """Raise ``InputError`` for a parameter of :func:`prune_graph` out of its range."""
    if not (np.isfinite(prune_factor) and prune_factor >= 0):
        raise InputError(f"prune_graph: prune_factor must be a finite number >= 0, got {prune_factor!r}")
    if not (np.isfinite(min_length) and min_length >= 0):
        raise InputError(f"prune_graph: min_length must be a finite number of metres >= 0, got {min_length!r}")
    if int(min_end_nodes) != min_end_nodes or min_end_nodes < 0:
        raise InputError(f"prune_graph: min_end_nodes must be an integer >= 0, got {min_end_nodes!r}")
    if not (np.isfinite(rise_weight) and rise_weight >= 0):
        raise InputError(f"prune_graph: rise_weight must be a finite number >= 0, got {rise_weight!r}")
    if not (np.isfinite(upper_body) and 0 <= upper_body <= 1):
        raise InputError(f"prune_graph: upper_body must be a fraction in [0, 1], got {upper_body!r}")
    if not (np.isfinite(cut_weight) and cut_weight >= 0):
        raise InputError(f"prune_graph: cut_weight must be a finite number of metres >= 0, got {cut_weight!r}")
    if not (np.isfinite(cut_gap) and cut_gap >= 0):
        raise InputError(f"prune_graph: cut_gap must be a finite number of metres >= 0, got {cut_gap!r}")


@dataclasses.dataclass
class _PruneTree:
    """The tree as pruning changes it, in Python lists (the removal loop is scalar work on ~10^2
    nodes): ``parent``, ``step`` (each node's edge length to its parent), ``degree``, the end nodes
    other than the root (``ends``) and the count of all end nodes, the root included at degree 1
    (``n_ends``)."""

    parent: list[int]
    step: list[float]
    degree: list[int]
    ends: set[int]
    n_ends: int

    @classmethod
    def of(cls, graph: SkeletalGraph) -> _PruneTree:
        n = graph.n_nodes
        step = np.zeros(n)
        step[1:] = np.linalg.norm(graph.positions[1:] - graph.positions[graph.parent[1:]], axis=1)
        degree = graph.degree().tolist()
        ends = {i for i in range(1, n) if degree[i] == 1}
        return cls(graph.parent.tolist(), step.tolist(), degree, ends, len(ends) + (degree[0] <= 1))


def _short_thresholds(graph: SkeletalGraph, prune_factor: float, min_length: float) -> list[float]:
    """The paper's rule, per junction node: a branch hanging from node j is short when shorter than
    ``max(min_length, prune_factor * radius[j])`` (the local thickness; ``min_length`` its floor)."""
    return np.maximum(min_length, prune_factor * graph.radius).tolist()


def _rise_on_upper_body(graph: SkeletalGraph, rise_weight: float, upper_body: float):
    """Addition to the paper: the rank of a short branch from end ``e`` to junction ``j`` rises by
    ``rise_weight`` times the height ``e`` rises above ``j`` (negative when it hangs below), where
    ``j`` lies on the upper body: higher than ``upper_body`` times the root's height above the
    graph's lowest node (z is up). Returns the node heights and each node's weight as a junction
    (``rise_weight`` on the upper body, else 0): the rank takes ``weight[j] * (height[e] -
    height[j])``. ``rise_weight=0`` turns it off.

    Why: when tucked arms merge with the chest into one blob, its hands and elbows are all short
    branches of about the same length; the elbows hang down from the blob and the hands, held up
    to the face or chest, rise from it. Below the hips the rank stays the length: where a foot
    splits at the ankle, the real foot is the branch that points down, and a hand hanging by the
    thigh leaves the body at the hip."""
    z = graph.positions[:, 2]
    height = z.tolist()
    lowest = min(height)
    upper_from = lowest + upper_body * (height[0] - lowest)
    return height, ((z > upper_from) * float(rise_weight)).tolist()


def _cut_loop_discounts(
    graph: SkeletalGraph, tree: _PruneTree, cut_weight: float, cut_gap: float, min_end_nodes: int
) -> dict[int, float]:
    """Addition to the paper: ``cut_weight`` metres come off the rank of an end node at a cut loop,
    one whose voxels touch those of a node more than ``cut_gap`` metres away along the graph
    (:func:`cut_gaps`). Returns the discount of each end node; ``cut_weight=0`` turns it off (all
    zero), as does a graph without voxels (``from_padded``).

    Why: an arm whose hand rests on the hip or whose forearm lies against the chest forms a loop in
    the hull, and scooping cuts it where its two fronts meet, often at the elbow, leaving a stub
    there that imitates a hand."""
    discount = dict.fromkeys(tree.ends, 0.0)
    if cut_weight > 0 and tree.n_ends > min_end_nodes:
        listed = sorted(tree.ends)
        discount.update(zip(listed, np.where(cut_gaps(graph, listed) > cut_gap, cut_weight, 0.0).tolist()))
    return discount


def _remove_short_branches(
    graph: SkeletalGraph,
    tree: _PruneTree,
    threshold: list[float],
    height: list[float],
    rise: list[float],
    discount: dict[int, float],
    min_end_nodes: int,
) -> SkeletalGraph:
    """Remove the short branch of lowest rank, one at a time, until none is short or
    ``min_end_nodes`` end nodes are left; the graph without them. The rank of the branch from end
    ``e`` to junction ``j``: ``length + rise[j] * (height[e] - height[j]) - discount[e]`` (with the
    additions off, its length)."""
    n = graph.n_nodes
    alive = [True] * n
    owner = list(range(n))  # removed node -> the junction its branch hung from
    ends, degree, parent, step, n_ends = tree.ends, tree.degree, tree.parent, tree.step, tree.n_ends
    while n_ends > min_end_nodes:
        best = None
        for e in ends:
            length, j = 0.0, e
            while True:  # up the end branch to the nearest junction (degree >= 3) or the root
                length += step[j]
                j = parent[j]
                if j == 0 or degree[j] >= 3:
                    break
            if degree[j] < 3:  # reached the root without a junction: the root's branch
                continue
            if length < threshold[j]:
                rank = length + rise[j] * (height[e] - height[j]) - discount[e]
                if best is None or rank < best[0]:
                    best = (rank, e, j)
        if best is None:
            break
        _, e, junction = best
        j = e
        while j != junction:
            alive[j] = False
            owner[j] = junction
            j = parent[j]
        degree[junction] -= 1  # stays >= 2: the junction never becomes an end node
        ends.discard(e)
        n_ends -= 1
    if all(alive):
        return graph
    return _without(graph, np.asarray(alive), np.array(owner))


def drop_branch(graph: SkeletalGraph, end: int | np.integer) -> SkeletalGraph:
    """The graph without the end branch of ``end`` (an end node, not the root): its nodes from
    ``end`` up to the nearest junction (degree >= 3), the junction kept and given their voxels, as
    one step of :func:`prune_graph` removes them. Raises ``InputError`` when ``end`` is no end node
    or its branch reaches the root without a junction (the root's own branch)."""
    n = graph.n_nodes
    degree = graph.degree()
    if isinstance(end, bool) or not (0 < int(end) < n) or degree[int(end)] != 1:
        raise InputError(f"drop_branch: end must be an end node of the graph other than the root, got {end!r}")
    alive = np.ones(n, dtype=bool)
    owner = np.arange(n)
    j = int(end)
    branch = []
    while True:
        branch.append(j)
        j = int(graph.parent[j])
        if j == 0 or degree[j] >= 3:
            break
    if degree[j] < 3:
        raise InputError(f"drop_branch: node {end} ends the root's own branch (no junction between it and the root)")
    alive[branch] = False
    owner[branch] = j
    return _without(graph, alive, owner)


def _without(graph: SkeletalGraph, alive: np.ndarray, owner: np.ndarray) -> SkeletalGraph:
    """``graph`` with only the ``alive`` nodes, renumbered in their old order; a removed node's
    voxels and contacts go to ``owner[node]`` (resolved through removed owners)."""
    n = graph.n_nodes
    keep = np.flatnonzero(alive)
    new_index = np.full(n, -1, np.int64)
    new_index[keep] = np.arange(keep.size)
    owner_arr = owner
    for _ in range(n):  # resolve chains: a junction may itself have been removed later
        nxt = owner_arr[owner_arr]
        if np.array_equal(nxt, owner_arr):
            break
        owner_arr = nxt
    old_parent = graph.parent[keep]
    new_parent = np.where(old_parent >= 0, new_index[np.maximum(old_parent, 0)], -1)
    nov = graph.node_of_voxel
    # one gather through the composed table; its extra last entry maps nov -1 (no node) to -1
    new_nov = np.append(new_index[owner_arr], -1)[nov] if nov.size else nov
    contacts = graph.end_contacts
    if contacts.shape[0]:
        # the remaining end nodes' contacts; a removed node's pass to the junction that takes its voxels
        contacts = contacts[alive[contacts[:, 0]]]
        contacts = node_pairs(new_index[contacts[:, 0]], new_index[owner_arr[contacts[:, 1]]], keep.size)
    return SkeletalGraph(graph.positions[keep], new_parent, graph.radius[keep], graph.voxels, new_nov, contacts)


# ---------------------------------------------------------------------------------------- cut loops
def cut_gaps(graph: SkeletalGraph, ends) -> Float[np.ndarray, E]:
    """For each node of ``ends``: the longest path along the graph (metres) from it to a node whose
    voxels touch its own (26-neighbours). Scooping cuts each loop of the hull (a hand on the hip, a
    forearm against the face) where its two fronts meet, and the nodes on the two sides of the cut
    touch in the voxels but lie far apart along the tree; at a limb's own tip the touching nodes
    are its neighbours along the branch. The touching pairs are ``graph.end_contacts`` when given
    and ``ends`` are end nodes, else :func:`voxel_contacts`; zeros when the graph has no voxels
    either (e.g. ``from_padded``)."""
    ends = np.asarray(ends, dtype=np.int64)
    gaps = np.zeros(ends.size)
    if ends.size == 0:
        return gaps
    n = graph.n_nodes
    given = graph.end_contacts
    # the given contacts hold those of end nodes only
    if given.shape[0] and np.all(graph.degree()[ends] <= 1):
        contacts = given
    else:
        contacts = voxel_contacts(graph, ends)
    slot = np.full(n, -1, np.int64)
    slot[ends] = np.arange(ends.size)
    keep = slot[contacts[:, 0]] >= 0
    if not keep.any():
        return gaps
    first, second = contacts[keep, 0], contacts[keep, 1]
    # tree path lengths through the lowest common ancestor, the deepest node both paths to the root share
    step = np.zeros(n)
    child = graph.parent >= 0
    step[child] = np.linalg.norm(graph.positions[child] - graph.positions[graph.parent[child]], axis=1)
    anc, dist = _ancestors_and_depths(graph.parent, step)
    common = np.where(anc[first] & anc[second], dist, -np.inf).max(axis=1)
    np.maximum.at(gaps, slot[first], dist[first] + dist[second] - 2.0 * common)
    return gaps


def _ancestors_and_depths(parent: np.ndarray, step: np.ndarray):
    """For a tree of ``parent`` pointers (-1 at the root) and parent-edge lengths ``step``: the
    (N, N) ancestor table (``anc[i, j]``: j is i or an ancestor of i) and each node's path length
    from the root, by pointer jumping (log2 of the depth passes, no loop over nodes)."""
    n = parent.size
    jump = np.where(parent >= 0, parent, np.arange(n))
    anc = np.eye(n, dtype=bool)
    anc[np.arange(n), jump] = True
    dist = step.copy()
    while True:  # invariant: anc[i] holds the path from i to jump[i], dist[i] its length
        further = jump[jump]
        if np.array_equal(further, jump):
            return anc, dist
        anc |= anc[jump]
        dist = dist + dist[jump]
        jump = further


def voxel_contacts(graph: SkeletalGraph, nodes) -> Int[np.ndarray, "K 2"]:
    """The pairs ``(a, j)`` of a node ``a`` of ``nodes`` and another node ``j`` with a voxel of one a
    26-neighbour of a voxel of the other (voxels of node -1, dropped by scooping, belong to no node),
    from ``graph.voxels``, sorted, each once: the reference for the end contacts that
    ``scoop_skeleton`` finds on its blocks. ``(0, 2)`` without voxels."""
    nodes = np.asarray(nodes, dtype=np.int64)
    nov = graph.node_of_voxel
    n = graph.n_nodes
    if graph.voxels.shape[0] == 0 or nodes.size == 0:
        return np.zeros((0, 2), np.int64)
    # Linear indices into the voxels' bounding box, one voxel of margin (column by column: a
    # reduction over the short axis of the (V, 3) array is much slower).
    columns = [graph.voxels[:, i] for i in range(3)]
    lows = [int(c.min()) - 1 for c in columns]
    dims = [int(c.max()) - low + 2 for c, low in zip(columns, lows)]
    strides = np.array([dims[1] * dims[2], dims[2], 1])
    linear = sum((c - low) * stride for c, low, stride in zip(columns, lows, strides))
    owner = np.full(dims[0] * dims[1] * dims[2], -1, np.int64)
    owner[linear] = nov
    wanted = np.zeros(n + 1, bool)  # the last entry: node -1
    wanted[nodes] = True
    at = np.flatnonzero(wanted[nov])
    other = owner[linear[at][:, None] + NEIGHBOURS_26 @ strides]
    mine = np.broadcast_to(nov[at][:, None], other.shape)
    touching = (other >= 0) & (other != mine)
    return node_pairs(mine[touching], other[touching], n)


def node_pairs(a: Int[np.ndarray, P], b: Int[np.ndarray, P], n: int) -> Int[np.ndarray, "K 2"]:
    """The distinct pairs ``(a[i], b[i])`` with ``a[i] != b[i]`` (nodes below ``n``), sorted."""
    differ = a != b
    keys = a[differ] * n + b[differ]
    if n <= 1024:  # a table of all pairs is cheaper than sorting the (many repeated) keys
        seen = np.zeros(n * n, bool)
        seen[keys] = True
        keys = np.flatnonzero(seen)
    else:
        keys = np.unique(keys)
    return np.stack([keys // n, keys % n], axis=1)
