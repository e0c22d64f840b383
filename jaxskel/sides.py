"""Left and right, and the interior nodes neck and pelvis (paper §3.2's post-processing and §3.3,
eqs. 5-6), jitted.

The matching cannot tell left from right (the template is symmetric); :func:`interior_and_sides`
decides them from the body's own geometry (an addition to the paper, ``MatchOptions.left_right``)
and finds the neck and pelvis nodes of eq. 6. Paths and distances are measured from the labelled
head's end node, which need not be the graph's root.
"""

from __future__ import annotations

from typing import NamedTuple, cast

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from jaxskel.errors import InputError
from jaxskel.geodesic import Geodesics
from jaxskel.graph import PaddedGraph
from jaxskel.template_graph import TemplateDescriptors, scale_template

# A field the stage does not read: None at runtime (each array passed costs dispatch time).
_UNREAD = cast(Array, None)

_HIGHEST = jax.lax.Precision.HIGHEST  # GPUs would otherwise multiply float32 in TF32 (~1e-3 relative)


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


def _interior_nodes(
    geo: Geodesics, mask, assign, interior, tree: _RootedAt, hands: bool = True, on_paths_only: bool = True
):
    """Eq. 6: the nodes whose descriptor F_G(v) (eq. 5) is nearest F_G'(Neck), F_G'(Pelvis).

    Joints without a node are left out of the descriptor (both sides of the difference); so are the
    hands when ``hands`` is False and a foot is labelled (see ``MatchOptions.interior_hands``). With
    ``on_paths_only`` (``MatchOptions.interior_on_paths``) the candidates are the nodes on the paths
    from the head (``tree``'s root) to the labelled end nodes (all real nodes when none is labelled,
    or without the restriction, as in the paper): a node on a spurious branch has every distance
    larger than where the branch leaves the body, which eq. 6 can prefer when the template's
    distances are larger than the graph's, but a neck or pelvis is never there.
    """
    present = assign >= 0
    columns = jnp.maximum(assign, 0)
    if not hands:
        feet = present[_FOOT_L] | present[_FOOT_R]
        present = present & ~(
            feet & (jnp.arange(present.shape[0]) >= _HAND_L) & (jnp.arange(present.shape[0]) <= _HAND_R)
        )
    descriptor = geo.node_to_end[:, columns]  # (M, 5)
    weight = present.astype(jnp.float32)
    diff = descriptor[:, None, :] - interior[None, :, :]  # (M, 2, 5)
    score = jnp.sum(diff**2 * weight[None, None, :], axis=-1)
    candidate = mask
    if on_paths_only:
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


class SideLabels(NamedTuple):
    """What :func:`interior_and_sides` decides (a pytree of device arrays).

    ``nodes`` (7,): graph node per :data:`~jaxskel.skeleton.LABELLED_JOINTS` (-1 when missing).
    ``assign`` (5,): end-node slot per END_JOINT after the swaps (-1 when none). ``swaps`` (2,):
    (arms, legs) exchanged. ``margins`` (2,): (arms, legs) signed evidence in metres (positive: the
    Hungarian's sides were right). ``left_axis`` (3,): the subject's left from the legs' hinges (unit
    vector; zeros without feet or without the rule).
    """

    nodes: Int[Array, 7]
    assign: Int[Array, 5]
    swaps: Bool[Array, 2]
    margins: Float[Array, 2]
    left_axis: Float[Array, 3]


def _legs_left(positions, tree: _RootedAt, template: TemplateDescriptors, present, node):
    """Step 1 of the rule: the subject's left from the legs' own hinges; also the feet's end nodes
    and ancestor rows, and whether both feet are there."""
    # A knee only bends backwards and a foot points forwards from the shin, so (foot + thigh) x shin
    # points to the subject's left whatever the facing, lean or leg pose (z up, right-handed). Ankle,
    # knee and hip are the nodes at the template's distances up each foot branch; where exactly the
    # ankle is hardly matters, since moving it along the shin or the foot changes the cross product
    # to second order only.
    depth = tree.depth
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
    return left, feet_paths, both_feet


def _limb_anchors(
    positions,
    tree: _RootedAt,
    template: TemplateDescriptors,
    present,
    node,
    feet_paths,
    both_feet,
    pelvis,
    arm_anchor: str,
):
    """Steps 2-3's representatives: for each limb (HandL, HandR, FootL, FootR) the node near its
    shoulder or hip, and the node where its path meets its reference path (for a limb alone)."""
    # ``offsets`` down its own branch from where its path meets a reference path. Legs: the
    # partner's (they meet at the crotch). Arms (``arm_anchor="torso"``): the trunk's, from the head
    # to the crotch, so that the node lies on the arm wherever the arm leaves the trunk (an arm held
    # against the body leaves it low, and the other arm's path would run down the trunk);
    # ``"partner"``: the other arm's. Without feet, the trunk ends at the pelvis node; a limb without
    # its partner is measured from the path to the pelvis and compared with that node on the midline.
    depth = tree.depth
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
    return positions[marks], positions[tops]  # (4, 3) each


def _left_right(
    positions,
    geo: Geodesics,
    tree: _RootedAt,
    template: TemplateDescriptors,
    assign,
    pelvis,
    arm_axis: str,
    arm_anchor: str,
):
    """The left/right rule of :func:`interior_and_sides`: ``(assign, swaps, margins, left)``."""
    present = assign >= 0
    node = jnp.where(present, geo.end_nodes[jnp.maximum(assign, 0)], 0)
    left, feet_paths, both_feet = _legs_left(positions, tree, template, present, node)
    points, midline = _limb_anchors(positions, tree, template, present, node, feet_paths, both_feet, pelvis, arm_anchor)

    def side(first, second, axis):
        k_l, k_r = first - 1, second - 1
        p_l, p_r = present[first], present[second]
        delta = jnp.where(
            p_l & p_r,
            points[k_l] - points[k_r],
            jnp.where(p_l, points[k_l] - midline[k_l], jnp.where(p_r, midline[k_r] - points[k_r], 0.0)),
        )
        return jnp.dot(delta, axis, precision=_HIGHEST)

    leg_margin = side(_FOOT_L, _FOOT_R, left)
    swap_legs = leg_margin < 0
    if arm_axis == "hips":
        # The arms are judged along the decided hip axis, which turns with the torso.
        axis = points[_FOOT_L - 1] - points[_FOOT_R - 1]
        axis, axis_norm = _unit(jnp.where(swap_legs, -axis, axis))
        arm_left = jnp.where(both_feet & (axis_norm > 1e-6), axis, left)  # 1e-6 m: no axis to speak of
    else:
        arm_left = left
    arm_margin = side(_HAND_L, _HAND_R, arm_left)
    swap_arms = arm_margin < 0
    assign = _swap(_swap(assign, _HAND_L, _HAND_R, swap_arms), _FOOT_L, _FOOT_R, swap_legs)
    return assign, jnp.stack([swap_arms, swap_legs]), jnp.stack([arm_margin, leg_margin]), left


def _sides(
    graph: PaddedGraph,
    geo: Geodesics,
    template: TemplateDescriptors,
    scale,
    assign,
    left_right: bool,
    arm_axis: str,
    arm_anchor: str,
    interior_hands: bool,
    interior_on_paths: bool,
) -> SideLabels:
    template = scale_template(template, scale)
    positions = jnp.asarray(graph.positions, jnp.float32)
    mask = jnp.asarray(graph.mask, bool)
    assign = jnp.asarray(assign, jnp.int32)
    # Everything below measures along paths from the labelled head, which is not the root when a
    # raised hand was the highest voxel.
    tree = _rooted_at(geo, mask, assign[_HEAD])
    neck, pelvis = _interior_nodes(geo, mask, assign, template.interior, tree, interior_hands, interior_on_paths)
    margins = jnp.zeros(2, jnp.float32)
    swaps = jnp.zeros(2, bool)
    left = jnp.zeros(3, jnp.float32)
    if left_right:
        assign, swaps, margins, left = _left_right(positions, geo, tree, template, assign, pelvis, arm_axis, arm_anchor)
        # Again with the final labels.
        neck, pelvis = _interior_nodes(geo, mask, assign, template.interior, tree, interior_hands, interior_on_paths)
    ends = jnp.where(assign >= 0, geo.end_nodes[jnp.maximum(assign, 0)], -1)
    nodes = jnp.concatenate([ends, jnp.stack([neck, pelvis])]).astype(jnp.int32)
    return SideLabels(nodes, assign, swaps, margins, left)


_sides_jit = jax.jit(
    _sides, static_argnames=("left_right", "arm_axis", "arm_anchor", "interior_hands", "interior_on_paths")
)


#: How the arms' sides are judged (``MatchOptions.arm_axis``, ``arm_anchor``; see :func:`interior_and_sides`).
ARM_AXES = ("feet", "hips")
ARM_ANCHORS = ("torso", "partner")


def interior_and_sides(
    graph: PaddedGraph,
    geodesics: Geodesics,
    template: TemplateDescriptors,
    assign: Int[ArrayLike, 5],
    left_right: bool = True,
    arm_axis: str = "feet",
    arm_anchor: str = "torso",
    interior_hands: bool = False,
    interior_on_paths: bool = True,
    scale: float | Float[ArrayLike, ""] = 1.0,
) -> SideLabels:
    """Left/right and the neck and pelvis nodes (jitted).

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
       2; ``"hips"``). The defaults are the robust pair: an arm held against the body leaves the
       trunk low, so the other arm's path runs down the trunk and the partner's branch point is no
       shoulder; and the hip points lie just below the crotch, close to the midline, so the hip
       axis is a poor direction.

    A limb whose partner is missing is measured from where its path meets the path to the pelvis
    (for an arm: where it leaves the torso; for a leg: the pelvis) and compared with that node. Without
    feet there is no ``l`` and nothing is swapped. The neck and pelvis (eq. 6) are found before the
    rule (for the missing partners) and again with the final labels.

    Arguments:
        graph: the padded skeletal graph (only ``positions`` and ``mask`` are read).
        geodesics: its :class:`~jaxskel.geodesic.Geodesics` (only ``depth``, ``ancestors``,
            ``end_nodes`` and ``node_to_end`` are read).
        template: the template graph G' (:class:`~jaxskel.template_graph.TemplateDescriptors`).
        assign: end-node slot (row of ``geodesics.end_nodes``) per END_JOINT, -1 where none, from
            :func:`jaxskel.assign.assign_end_nodes`.
        left_right: apply the left/right rule (static); False keeps the Hungarian's arbitrary sides.
        arm_axis: ``"feet"`` or ``"hips"`` (static, step 3).
        arm_anchor: ``"torso"`` or ``"partner"`` (static, step 3).
        interior_hands: eq. 5's descriptor includes the hands even when a foot is labelled, as the
            paper does (static; see ``MatchOptions.interior_hands``).
        interior_on_paths: eq. 6's argmin only over the nodes on the paths from the head to the
            labelled end nodes (static; False: all nodes, as the paper does).
        scale: the template's lengths are multiplied by this (traced; see
            :func:`jaxskel.template_graph.graph_scale`).

    Returns:
        :class:`SideLabels` (device arrays).
    """
    if arm_axis not in ARM_AXES:
        raise InputError(f"arm_axis: expected one of {ARM_AXES}, got {arm_axis!r}")
    if arm_anchor not in ARM_ANCHORS:
        raise InputError(f"arm_anchor: expected one of {ARM_ANCHORS}, got {arm_anchor!r}")
    # Only the fields the stage reads go in: every array passed costs dispatch time.
    graph = PaddedGraph(graph.positions, _UNREAD, graph.mask, _UNREAD)
    geodesics = Geodesics(
        geodesics.depth,
        geodesics.ancestors,
        geodesics.end_nodes,
        _UNREAD,
        _UNREAD,
        _UNREAD,
        geodesics.node_to_end,
        _UNREAD,
        _UNREAD,
        _UNREAD,
    )
    return _sides_jit(
        graph,
        geodesics,
        template,
        scale,
        np.asarray(assign, np.int32),
        bool(left_right),
        arm_axis,
        arm_anchor,
        bool(interior_hands),
        bool(interior_on_paths),
    )
