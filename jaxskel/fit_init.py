"""The skeleton's initialisation from the seven labelled graph nodes (paper §3.3).

The paper initialises its skeleton model from the labelled nodes (head, hands, feet, neck, pelvis)
before the fit (:mod:`jaxskel.fit`) refines it. Here the initial pose is built in these steps:

1. Torso: the pelvis on its label (or the rest pose placed by whichever torso label there is), the
   spine turned so that pelvis -> neck points at the neck label (:func:`_place_torso`).
2. Yaw: the torso's left-right axis from the legs' hinges when given, else from the feet's and
   hands' label differences (:func:`_facing`); the shoulders' own axis when given
   (:func:`_shoulder_axis`).
3. Limbs: two-bone inverse kinematics of each arm and leg towards its end label, the elbow (knee)
   on the circle about the shoulder-hand (hip-foot) axis (:func:`_pose`). Without a graph each
   limb keeps the template's bend.
4. With a graph, the bends that put each limb's bones closest to the graph's nodes
   (:func:`_bend_limbs`); where neither the legs' axis nor all four limb labels fix the yaw, a
   search of the torso's turn about its up axis with the bends (:func:`_search_yaw`). An arm is
   scored against the nodes off the trunk only, an addition beyond the paper
   (``InitParams.arms_off_trunk=False`` switches it off).
5. Hanging elbows, an addition beyond the paper: an arm whose branch off the trunk is shorter than
   ``InitParams.hang_arm_length`` arm lengths lies along the torso, where its branch says nothing
   of the bend; its elbow hangs at the side of the hull (:func:`_hang_elbows`).
   ``InitParams.hang_arm_length=0`` switches the step off.
6. The shoulders follow the chest's axis when it is given, turned apart from the hips (in
   :func:`_rest_directions`).

Every bone has exactly the template's length. Shapes are fixed and every float is traced
(:class:`InitParams` floats included); the counts of :class:`InitParams` are static.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Real

from jaxskel.errors import InputError
from jaxskel.fit_common import (
    ARM_BONES,
    ARM_OF_BONE,
    BONE_CHILD,
    BONE_PARENT,
    BONE_TO,
    ELBOW_BONES,
    ELBOWS,
    LABEL_JOINT,
    N_BONES,
    PELVIS,
    TRUNK,
    bone_lengths_of,
    check_graph,
    edge_lengths,
    init_inputs,
    label_paths,
)
from jaxskel.graph import PaddedGraph
from jaxskel.skeleton import BONES, JOINT_INDEX, JOINTS, LABELLED_JOINTS, Template


class InitParams(eqx.Module):
    """Settings of the initialisation from the labelled nodes (:func:`init_joints_from_labels`).

    Float fields are traced (sweeping them does not recompile); the counts set array shapes and
    are static (part of the compiled program).
    """

    samples_per_bone: int = eqx.field(static=True, default=3)
    """Points per bone, at ``(k + 0.5) / K`` of its length, whose distances to the graph's nodes
    score a candidate pose. Usual 2-5: more cost time, fewer miss a bone's bend."""
    n_bends: int = eqx.field(static=True, default=12)
    """Bends tried per limb with a graph: turns of the elbow (knee) about the shoulder-hand
    (hip-foot) axis, evenly spaced over a full turn, 0 the template's bend. Usual 8-24."""
    n_yaw: int = eqx.field(static=True, default=8)
    """Turns of the torso about its up axis tried where neither the legs' left axis nor all four
    limb labels fix the torso's facing, evenly spaced over a full turn. Usual 4-16."""
    n_coarse_bends: int = eqx.field(static=True, default=4)
    """Bends per limb tried with each of those turns; the best turn and its half-turn flip then
    take the ``n_bends`` bends. Usual 2-6."""
    arms_off_trunk: bool = eqx.field(static=True, default=True)
    """Score the arms' bones against the graph's nodes off the trunk (the path head -> pelvis)
    only, as the fit draws them (``FitParams.free_arm_length``), an addition beyond the paper: an
    arm hanging against the torso otherwise picks the bend that lays it on the spine. False
    switches it off: every bone is scored against every node."""
    n_hang_bends: int = eqx.field(static=True, default=36)
    """Bends tried for a hanging elbow (``hang_arm_length``), evenly spaced over a full turn: 36 is
    10 degrees, about 4 cm of the elbow's circle. Usual 24-72."""
    cost_cap: Real[ArrayLike, ""] = 0.05**2
    """Squared distance (m²) beyond which a bone sample's distance to the graph stops counting, so
    that one far-off limb (a bend not yet right, a label on a spurious branch) does not outvote the
    rest. Usual 0.03²-0.1²."""
    foot_side_weight: Real[ArrayLike, ""] = 2.0
    """Weight of the feet's label difference (left - right) in the torso's left-right axis when no
    left axis is given: the feet's stance turns less with the walking stride than the hands' swing."""
    hand_side_weight: Real[ArrayLike, ""] = 1.0
    """Weight of the hands' label difference (left - right) in the same axis."""
    hang_arm_length: Real[ArrayLike, ""] = 0.7
    """Hanging elbows (an addition beyond the paper): an arm whose branch off the trunk (the graph
    path head -> pelvis) is shorter than this many times the arm's length (upper arm + forearm)
    lies along the torso, merged with it in the hull, and its branch says nothing of the bend: its
    elbow hangs at the side of the hull (``elbow_depth``). 0 switches the rule off: every arm takes
    its bend from the graph, the plain initialisation. Usual 0.5-0.85 (the fit draws an arm to
    its branch only from ``FitParams.free_arm_length`` arm lengths up)."""
    elbow_depth: Real[ArrayLike, ""] = 0.05
    """Depth (m) inside the hull, the union of the graph's scoop balls (node position, scoop
    radius), where a hanging elbow goes: of ``n_hang_bends`` bends, the one of least height plus
    ``elbow_depth_weight`` times the distance of its depth from this. The lowest bend of an arm
    against the torso lies inside the torso, while the elbow joint lies about one arm's thickness
    inside the body's outline. Usual 0.04-0.06."""
    elbow_depth_weight: Real[ArrayLike, ""] = 1.0
    """Weight of the depth term against the height term (m per m) in that choice. Usual 0.5-2."""

    def __check_init__(self):
        counts = {
            name: getattr(self, name)
            for name in ("samples_per_bone", "n_bends", "n_yaw", "n_coarse_bends", "n_hang_bends")
        }
        bad = {name: n for name, n in counts.items() if not isinstance(n, (int, np.integer)) or int(n) < 1}
        if bad:
            raise InputError(f"InitParams: expected integer counts >= 1, got {bad}")


# --------------------------------------------------------------------------------------------
# Index tables

_LIMBS = tuple(
    tuple(JOINT_INDEX[j] for j in chain)
    for chain in (
        ("ShoulderL", "ElbowL", "HandL"),
        ("ShoulderR", "ElbowR", "HandR"),
        ("HipL", "KneeL", "FootL"),
        ("HipR", "KneeR", "FootR"),
    )
)
_BONE_OF_CHILD = {c: b for b, (_, c) in enumerate(BONES)}
_LABEL_OF_JOINT = {j: i for i, j in enumerate(LABEL_JOINT.tolist())}
_HAND_LABELS = np.array([LABELLED_JOINTS.index("HandL"), LABELLED_JOINTS.index("HandR")])
_SHOULDER_BONES = np.array([BONE_TO["ShoulderL"], BONE_TO["ShoulderR"]])
# Bones of each limb and of the torso (for the per-limb costs of the search).
_LIMB_BONES = tuple((_BONE_OF_CHILD[mid], _BONE_OF_CHILD[end]) for _, mid, end in _LIMBS)
_TORSO_BONES = tuple(b for b in range(N_BONES) if not any(b in lb for lb in _LIMB_BONES))
_LIMB_END_LABELS = np.array([LABELLED_JOINTS.index(j) for j in ("HandL", "HandR", "FootL", "FootR")])
# Padding nodes (and nodes a cost must not see) are moved this far away (m) instead of masking
# every distance.
_FAR = 1e3
_ALL_BONES = np.arange(N_BONES)


# --------------------------------------------------------------------------------------------
# Vectors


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


def _rotate_about(v, axis, angle):
    """Rodrigues' rotation of v about the unit axis."""
    return v * jnp.cos(angle) + jnp.cross(axis, v) * jnp.sin(angle) + axis * jnp.dot(axis, v) * (1.0 - jnp.cos(angle))


def _nearest_node_d2(points, nodes):
    """Squared distance (P,) from each point (P,3) to the nearest node (M,3) (padding rows moved far
    away by the caller). Written coordinate by coordinate on the (P, M) plane, which XLA fuses into
    one loop; the |p|^2 + |n|^2 - 2 p.n form needs a matrix product over an axis of 3, a library
    call on XLA CPU."""
    d2 = sum((points[:, k][:, None] - nodes[:, k][None, :]) ** 2 for k in range(3))
    return jnp.min(d2, axis=1)


# --------------------------------------------------------------------------------------------
# Steps 1-3: the torso from the labels, its facing, the limbs by inverse kinematics


class _Body(NamedTuple):
    """What every candidate pose of one frame shares: the labels, the template and the torso."""

    rest: Array  # (15, 3) the template's rest pose
    lengths: Array  # (14,) bone lengths
    lab: Array  # (7, 3) the labelled nodes, 0 where unknown
    mask: Array  # (7,) which labels are known
    anchor: Array  # (3,) the pelvis
    neck_target: Array  # (3,) where the neck points
    up: Array  # (3,) the subject's up axis (pelvis -> neck)
    rest_frame: tuple  # (up, lateral, forward) of the rest pose, each (3,)
    shoulder_axis: Array  # (3,) the chest's left-right axis (either sign), where given
    has_shoulder_axis: Array  # () bool


def _place_torso(lab, mask, rest):
    """Step 1: the pelvis (anchor), the neck's target and the subject's up axis; and the rest
    pose's body frame (up: pelvis -> neck, lateral: right -> left, forward)."""
    dtype = rest.dtype

    def label(name):
        i = LABELLED_JOINTS.index(name)
        return lab[i], mask[i]

    head, has_head = label("Head")
    neck_l, has_neck = label("Neck")
    pelvis_l, has_pelvis = label("Pelvis")
    # Missing torso labels: place the rest pose by whatever torso label there is.
    rest_rel = rest - rest[PELVIS][None, :]
    anchor = jnp.where(
        has_pelvis,
        pelvis_l,
        jnp.where(
            has_neck,
            neck_l - rest_rel[JOINT_INDEX["Neck"]],
            jnp.where(has_head, head - rest_rel[JOINT_INDEX["Head"]], rest[PELVIS]),
        ),
    )
    neck_target = jnp.where(has_neck, neck_l, anchor + rest_rel[JOINT_INDEX["Neck"]])
    side = (
        rest[JOINT_INDEX["ShoulderL"]]
        - rest[JOINT_INDEX["ShoulderR"]]
        + rest[JOINT_INDEX["HipL"]]
        - rest[JOINT_INDEX["HipR"]]
    )
    up_r = _unit(rest_rel[JOINT_INDEX["Neck"]], jnp.array([0.0, 0.0, 1.0], dtype))
    lat_r = _orthogonal_unit(side, up_r, _any_perpendicular(up_r))
    fwd_r = jnp.cross(up_r, lat_r)
    up = _unit(neck_target - anchor, up_r)
    return anchor, neck_target, up, (up_r, lat_r, fwd_r)


def _facing(lab, mask, up, lat_r, left_axis, params: InitParams):
    """Step 2: the torso's left-right axis ``lat0`` (3,), perpendicular to ``up``, and whether the
    legs' hinges gave it. The legs' hinges (match's left/right rule) give the body's left whatever
    the stride; the hands' and feet's differences lean towards the walking direction by the stride."""
    dtype = lab.dtype
    lr = jnp.zeros(3, dtype)
    for left, right, w in (("FootL", "FootR", params.foot_side_weight), ("HandL", "HandR", params.hand_side_weight)):
        (pl, hl), (pr, hr) = ((lab[LABELLED_JOINTS.index(j)], mask[LABELLED_JOINTS.index(j)]) for j in (left, right))
        lr = lr + jnp.where(hl & hr, w, 0.0) * (pl - pr)
    lat0 = _orthogonal_unit(lr, up, _orthogonal_unit(lat_r, up, _any_perpendicular(up)))
    hinged = jnp.zeros((), bool)
    if left_axis is not None:
        left_axis = jnp.asarray(left_axis, dtype)
        hinged = jnp.linalg.norm(left_axis) > 0.5
        lat0 = jnp.where(hinged, _orthogonal_unit(left_axis, up, lat0), lat0)
    return lat0, hinged


def _shoulder_axis(shoulder_axis, dtype):
    """Step 2b: the shoulders' own left-right axis (the chest's, :func:`jaxskel.rules.chest_axis`)
    and whether it is given (non-zero): the upper body turns against the hips (a boxer's guard, a
    throw), while the legs' hinges turn with the feet's stance. Its sign comes from the torso's."""
    if shoulder_axis is None:
        return jnp.zeros(3, dtype), jnp.zeros((), bool)
    shoulder_axis = jnp.asarray(shoulder_axis, dtype)
    return shoulder_axis, jnp.linalg.norm(shoulder_axis) > 0.5


def _body(labelled, label_mask, rest, lengths, left_axis, shoulder_axis, params: InitParams):
    """Steps 1-2: the frame's :class:`_Body` and its left-right axis ``lat0`` and whether the legs'
    hinges gave it."""
    dtype = jnp.float32
    rest = jnp.asarray(rest, dtype)
    lengths = jnp.asarray(lengths, dtype)
    mask = jnp.asarray(label_mask, bool)
    lab = jnp.where(mask[:, None], jnp.asarray(labelled, dtype), 0.0)
    anchor, neck_target, up, rest_frame = _place_torso(lab, mask, rest)
    lat0, hinged = _facing(lab, mask, up, rest_frame[1], left_axis, params)
    axis, has_axis = _shoulder_axis(shoulder_axis, dtype)
    return _Body(rest, lengths, lab, mask, anchor, neck_target, up, rest_frame, axis, has_axis), lat0, hinged


def _frame_rotation(body: _Body, lat):
    """The rotation from the rest pose's (up, lateral, forward) frame to the subject's for a torso
    whose left is ``lat``."""
    up = body.up
    return jnp.stack([up, lat, jnp.cross(up, lat)], axis=1) @ jnp.stack(list(body.rest_frame), axis=0)


def _rest_directions(body: _Body, lat):
    """(14, 3) unit directions of the rest pose's bones turned with the torso (left ``lat``); the
    shoulder bones turned with the chest's axis where it is given (step 6)."""
    rest = body.rest
    rest_bones = rest[BONE_CHILD] - rest[BONE_PARENT]
    rest_dir = rest_bones @ _frame_rotation(body, lat).T
    lat_s = _orthogonal_unit(jnp.where(body.has_shoulder_axis, body.shoulder_axis, lat), body.up, lat)
    lat_s = jnp.where(jnp.dot(lat_s, lat) < 0, -lat_s, lat_s)
    rest_dir = rest_dir.at[_SHOULDER_BONES].set(rest_bones[_SHOULDER_BONES] @ _frame_rotation(body, lat_s).T)
    return rest_dir / jnp.maximum(jnp.linalg.norm(rest_dir, axis=-1, keepdims=True), 1e-9)


def _pose(body: _Body, lat, bends):
    """Step 3: joints (15, 3) for a torso facing ``lat`` (left) and each limb's bend turned by
    ``bends`` (4,) rad about its root-to-end axis from the template's bend."""
    fwd = jnp.cross(body.up, lat)
    rest_dir = _rest_directions(body, lat)
    lengths, lab, mask = body.lengths, body.lab, body.mask
    joints: list = [None] * len(JOINTS)  # each filled with an Array below
    joints[PELVIS] = body.anchor

    def place(child, direction):
        b = _BONE_OF_CHILD[child]
        joints[child] = joints[BONES[b][0]] + lengths[b] * _unit(direction, rest_dir[b])

    head, has_head = lab[LABELLED_JOINTS.index("Head")], mask[LABELLED_JOINTS.index("Head")]
    place(JOINT_INDEX["Neck"], body.neck_target - body.anchor)
    place(
        JOINT_INDEX["Head"],
        jnp.where(has_head, head - joints[JOINT_INDEX["Neck"]], rest_dir[_BONE_OF_CHILD[JOINT_INDEX["Head"]]]),
    )
    for root, _, _ in _LIMBS:
        place(root, rest_dir[_BONE_OF_CHILD[root]])
    # Two-bone inverse kinematics towards the labelled end node (the rest pose's end when it is
    # unknown); the elbow/knee lies on a circle about the root-to-end axis.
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


# --------------------------------------------------------------------------------------------
# Steps 4-5: the limbs' bends from the graph, the search of the torso's turn, hanging elbows


class _Scene(NamedTuple):
    """The graph as the candidate poses are scored against it, centred on the pelvis (fewer
    float32 digits lost)."""

    nodes: Array  # (M, 3) node positions less the pelvis; padding 1 km away
    arm_nodes: Array  # (M, 3) the same with the trunk's nodes moved away: what the arms see
    radius: Array  # (M,) scoop radii; padding -1 km
    on_path: Array  # (7, M) bool: the nodes from each label's node up to the root
    trunk: Array  # (M,) bool: the nodes on the path head -> pelvis (none if either label is missing)
    t: Array  # (K,) where each bone's samples lie along it


def _scene(graph: PaddedGraph, body: _Body, params: InitParams) -> _Scene:
    """The graph as the candidate poses are scored against it; the arms see only the nodes off
    the trunk (the path between the Head and Pelvis labels) with ``arms_off_trunk``."""
    dtype = body.lengths.dtype
    valid = jnp.asarray(graph.mask)
    nodes = jnp.where(valid[:, None], jnp.asarray(graph.positions, dtype) - body.anchor[None, :], _FAR)
    k = params.samples_per_bone
    t = (jnp.arange(k, dtype=dtype) + 0.5) / k
    on_path = label_paths(graph, body.lab)
    mask = body.mask
    trunk = (on_path[TRUNK[0]] ^ on_path[TRUNK[1]]) & mask[TRUNK[0]] & mask[TRUNK[1]]
    arm_nodes = jnp.where(trunk[:, None], _FAR, nodes) if params.arms_off_trunk else nodes
    radius = jnp.where(valid, jnp.asarray(graph.radius, dtype), -_FAR)
    return _Scene(nodes, arm_nodes, radius, on_path, trunk, t)


def _bone_costs(body: _Body, scene: _Scene, params: InitParams, joints, bones=_ALL_BONES):
    """Capped squared distances of each bone's samples to the nearest node, summed per bone
    (len(bones),); the arms' bones see only the nodes off the trunk."""
    k = params.samples_per_bone
    anchor, t = body.anchor, scene.t
    p, c = joints[BONE_PARENT[bones]] - anchor[None, :], joints[BONE_CHILD[bones]] - anchor[None, :]
    pts = (p[:, None, :] + t[None, :, None] * (c - p)[:, None, :]).reshape(-1, 3)
    arm = np.repeat(ARM_BONES[bones], k)
    d2 = jnp.concatenate([_nearest_node_d2(pts[~arm], scene.nodes), _nearest_node_d2(pts[arm], scene.arm_nodes)])
    order = np.argsort(np.concatenate([np.flatnonzero(~arm), np.flatnonzero(arm)]))
    return jnp.minimum(d2[order], params.cost_cap).reshape(len(bones), k).sum(axis=1)


def _limb_and_torso_costs(body, scene, params, lat, bend):
    """The four limbs' costs (4,) and the torso's for a pose with every limb turned by ``bend``."""
    bc = _bone_costs(body, scene, params, _pose(body, lat, jnp.full(len(_LIMBS), bend)))
    limbs = jnp.stack([bc[b1] + bc[b2] for b1, b2 in _LIMB_BONES])
    return limbs, sum(bc[b] for b in _TORSO_BONES)


_LIMB_BONE_LIST = np.array([b for pair in _LIMB_BONES for b in pair])


def _limb_costs(body, scene, params, lat, bend):
    """The four limbs' costs (4,): their bones only."""
    bc = _bone_costs(body, scene, params, _pose(body, lat, jnp.full(len(_LIMBS), bend)), _LIMB_BONE_LIST)
    return bc[0::2] + bc[1::2]


def _full_turns(n: int, dtype):
    """``n`` angles evenly spaced over a full turn, from 0."""
    return jnp.arange(n, dtype=dtype) * (2 * np.pi / n)


def _bend_limbs(body: _Body, scene: _Scene, params: InitParams, lat):
    """Step 4, the torso's facing kept: each limb's bend (4,), of ``n_bends``, whose bones lie
    closest to the graph."""
    fine = _full_turns(params.n_bends, body.lengths.dtype)
    return fine[jnp.argmin(jax.vmap(lambda bd: _limb_costs(body, scene, params, lat, bd))(fine), axis=0)]


def _search_yaw(body: _Body, scene: _Scene, params: InitParams, lat0):
    """Step 4, the facing searched: turns of the torso about the up axis, each with the best of a
    few bends per limb, then the best turn against its half-turn flip with the fine bends
    (shoulders and hips look the same turned half round: only the limbs tell them apart). Returns
    the torso's left (3,) and the limbs' bends (4,)."""
    dtype = body.lengths.dtype
    fine = _full_turns(params.n_bends, dtype)
    turns = _full_turns(params.n_yaw, dtype)
    lats = jax.vmap(lambda ang: _rotate_about(lat0, body.up, ang))(turns)
    coarse = _full_turns(params.n_coarse_bends, dtype)

    def costs(lat, bd):
        return _limb_and_torso_costs(body, scene, params, lat, bd)

    limbs, torso = jax.vmap(lambda lat: jax.vmap(lambda bd: costs(lat, bd))(coarse))(lats)
    best = jnp.argmin(torso[:, 0] + jnp.min(limbs, axis=1).sum(axis=1))
    pair = jnp.stack([lats[best], -lats[best]])
    limbs, torso = jax.vmap(lambda lat: jax.vmap(lambda bd: costs(lat, bd))(fine))(pair)
    pick = jnp.argmin(torso[:, 0] + jnp.min(limbs, axis=1).sum(axis=1))
    return pair[pick], fine[jnp.argmin(limbs[pick], axis=0)]


def _arms_bent_by_graph(graph: PaddedGraph, body: _Body, scene: _Scene, params: InitParams):
    """(2,) bool: which arms take their bend from the graph: those whose branch off the trunk is at
    least ``hang_arm_length`` arm lengths long, and those whose branch is unknown (a label
    missing). Every arm with ``hang_arm_length=0``."""
    dtype = body.lengths.dtype
    on_path, mask, lengths = scene.on_path, body.mask, body.lengths
    arm_paths = (on_path[TRUNK[0]][None, :] ^ on_path[_HAND_LABELS]) & ~scene.trunk[None, :]  # (2, M)
    arm_lengths = lengths[ARM_OF_BONE[ELBOW_BONES, 0]] + lengths[ARM_OF_BONE[ELBOW_BONES, 1]]
    known = mask[TRUNK[0]] & mask[TRUNK[1]] & mask[_HAND_LABELS]
    branch = arm_paths.astype(dtype) @ edge_lengths(graph).astype(dtype)
    return ~known | (branch >= params.hang_arm_length * arm_lengths)


def _hanging_costs(body: _Body, scene: _Scene, params: InitParams, lat, bend):
    """(2,): each elbow's height plus ``elbow_depth_weight`` times the distance of its depth in the
    hull (the union of the scoop balls) from ``elbow_depth``, every limb turned by ``bend``."""
    elbows = _pose(body, lat, jnp.full(len(_LIMBS), bend))[ELBOWS] - body.anchor[None, :]
    nodes = scene.nodes
    dist = jnp.sqrt(sum((elbows[:, k][:, None] - nodes[:, k][None, :]) ** 2 for k in range(3)))  # (2, M)
    depth = jnp.max(scene.radius[None, :] - dist, axis=1)
    return elbows[:, 2] + params.elbow_depth_weight * jnp.abs(depth - params.elbow_depth)


def _hang_elbows(body: _Body, scene: _Scene, params: InitParams, lat, bends, bent_by_graph):
    """Step 5: the arms not bent by the graph (:func:`_arms_bent_by_graph`) take, of
    ``n_hang_bends`` bends, the one that hangs the elbow lowest at the side of the hull
    (:func:`_hanging_costs`). Returns the limbs' bends (4,)."""
    hang = _full_turns(params.n_hang_bends, body.lengths.dtype)
    hanging = hang[jnp.argmin(jax.vmap(lambda bd: _hanging_costs(body, scene, params, lat, bd))(hang), axis=0)]
    return bends.at[:2].set(jnp.where(bent_by_graph, bends[:2], hanging))


# --------------------------------------------------------------------------------------------
# The initialisation


def init_one(
    labelled,
    label_mask,
    rest,
    lengths,
    graph: PaddedGraph | None,
    left_axis=None,
    shoulder_axis=None,
    params: InitParams = InitParams(),
):
    """The initial joints (15, 3) of one frame from arrays, unchecked, for use inside ``jit``:
    labelled (7, 3), label_mask (7,) bool, the template's rest pose (15, 3) and bone lengths (14,),
    the graph (or None: the template's bends), the left and shoulder axes (3,) (zeros or None:
    none). :func:`init_joints_from_labels` is the checked entry point."""
    body, lat0, hinged = _body(labelled, label_mask, rest, lengths, left_axis, shoulder_axis, params)
    if graph is None:
        return _pose(body, lat0, jnp.zeros(len(_LIMBS), body.lengths.dtype))
    scene = _scene(graph, body, params)
    bent_by_graph = _arms_bent_by_graph(graph, body, scene, params)

    def labels_axis():
        """The torso keeps the labels' (or the legs') left-right axis; the graph picks each limb's
        bend only, and an arm along the torso hangs its elbow."""
        return lat0, _hang_elbows(body, scene, params, lat0, _bend_limbs(body, scene, params, lat0), bent_by_graph)

    # With the legs' left axis, or with both hands and both feet labelled, that axis is kept: a
    # search for the turn whose bones lie closest to the graph picks wrong turns on scooped hulls,
    # where arms hanging by the torso lie near its nodes whichever side they start from. With
    # neither, the axis rests on one pair of labels (crossed legs turn it), and the search decides.
    sided = jnp.all(body.mask[_LIMB_END_LABELS]) | hinged
    lat, bends = jax.lax.cond(sided, labels_axis, lambda: _search_yaw(body, scene, params, lat0))
    have_graph = jnp.any(jnp.asarray(graph.mask))
    lat = jnp.where(have_graph, lat, lat0)
    bends = jnp.where(have_graph, bends, 0.0)
    return _pose(body, lat, bends)


@jax.jit
def _init_jit(labelled, label_mask, rest, lengths, left_axis, shoulder_axis, params):
    return init_one(labelled, label_mask, rest, lengths, None, left_axis, shoulder_axis, params)


@jax.jit
def _init_graph_jit(labelled, label_mask, rest, lengths, graph, left_axis, shoulder_axis, params):
    return init_one(labelled, label_mask, rest, lengths, graph, left_axis, shoulder_axis, params)


def init_joints_from_labels(
    labelled: Float[ArrayLike, "7 3"],
    template: Template,
    graph: PaddedGraph | None = None,
    label_mask: Bool[ArrayLike, 7] | None = None,
    *,
    bone_lengths: Float[ArrayLike, B] | None = None,
    left_axis: Float[ArrayLike, 3] | None = None,
    shoulder_axis: Float[ArrayLike, 3] | None = None,
    init_params: InitParams = InitParams(),
) -> Float[Array, "J 3"]:
    """Initial joints (15, 3) m from the seven labelled nodes (paper §3.3).

    Arguments:

    - ``labelled`` (7, 3) m: the nodes labelled as :data:`~jaxskel.skeleton.LABELLED_JOINTS`
      (Head, HandL, HandR, FootL, FootR, Neck, Pelvis); ``label_mask`` (7,) bool: which are known
      (default all).
    - ``template``: the subject's :class:`~jaxskel.skeleton.Template` (its rest pose; its bone
      lengths unless ``bone_lengths`` (14,) are given).
    - ``graph``: the frame's :class:`~jaxskel.graph.PaddedGraph`; None: each limb keeps the
      template's bend.
    - ``left_axis`` (3,), e.g. :attr:`jaxskel.match.Labels.left_axis`: the subject's left from the
      legs' hinges; when given (non-zero) the torso's left-right axis follows it instead of the
      hands' and feet's differences, which a walking stride turns.
    - ``shoulder_axis`` (3,), e.g. :func:`jaxskel.rules.chest_axis`: the shoulders' left-right
      axis (either sign; the torso's decides), when given (non-zero); else the shoulders turn with
      the torso.
    - ``init_params``: :class:`InitParams` (search sizes, the hanging elbows' rule).

    Returns the joints, :data:`~jaxskel.skeleton.JOINTS` order: the pelvis on its node, the torso
    turned so that pelvis -> neck points at the neck node, the head at its node, shoulders and
    hips at the template's rest offsets turned with the torso; elbows and knees by two-bone inverse
    kinematics towards the hand and foot nodes, bent as in the template or, with a graph, as the
    graph says (the module's steps). Bone lengths are exactly the template's. Jitted; the
    template's values and the float fields of ``init_params`` are traced.
    """
    labelled, mask, rest, left, shoulders = init_inputs(labelled, label_mask, template, left_axis, shoulder_axis)
    lengths = bone_lengths_of(template if bone_lengths is None else bone_lengths, "bone_lengths")
    if not isinstance(init_params, InitParams):
        raise InputError(f"init_params: expected an InitParams, got {type(init_params).__name__}")
    if graph is None:
        return _init_jit(labelled, mask, rest, lengths, left, shoulders, init_params)
    check_graph(graph)
    return _init_graph_jit(labelled, mask, rest, lengths, graph, left, shoulders, init_params)
