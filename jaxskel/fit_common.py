"""What the skeleton fit (:mod:`jaxskel.fit`) and its initialisation (:mod:`jaxskel.fit_init`) share.

- Index tables of the 15-joint skeleton (:data:`~jaxskel.skeleton.BONES` order): each bone's
  parent and child joint, the arms' bones, the elbows, the trunk's two labels.
- The skeletal graph's tree paths: which nodes lie on the path from a labelled node up to the root
  (:func:`label_paths`; the path between two labelled nodes is the exclusive or of theirs), and each
  edge's length.
- The checks of the public entry points' inputs, raising :class:`~jaxskel.errors.InputError`.

Internal to the two modules; users call :mod:`jaxskel.fit` and :mod:`jaxskel.fit_init`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from jaxskel.errors import InputError, describe_array
from jaxskel.graph import PaddedGraph
from jaxskel.skeleton import BONES, JOINT_INDEX, JOINTS, LABELLED_JOINTS, Template

N_JOINTS = len(JOINTS)
N_BONES = len(BONES)
N_LABELS = len(LABELLED_JOINTS)

PELVIS = JOINT_INDEX["Pelvis"]
BONE_PARENT = np.array([p for p, _ in BONES], dtype=np.int32)
BONE_CHILD = np.array([c for _, c in BONES], dtype=np.int32)
BONE_TO = {JOINTS[c]: b for b, (_, c) in enumerate(BONES)}  # bone index by its child joint's name
LABEL_JOINT = np.array([JOINT_INDEX[j] for j in LABELLED_JOINTS], dtype=np.int32)
# The upper arms and forearms.
ARM_BONES = np.array([JOINTS[c][:-1] in ("Elbow", "Hand") for _, c in BONES])
# Each arm bone's arm: its upper arm and forearm (other bones: the left arm's, unused).
ARM_OF_BONE = np.array(
    [
        [BONE_TO["Elbow" + side], BONE_TO["Hand" + side]]
        for side in (JOINTS[c][-1] if ARM_BONES[b] else "L" for b, (_, c) in enumerate(BONES))
    ],
    np.int32,
)
# The trunk: the graph path between the Head and Pelvis labels.
TRUNK = np.array([LABELLED_JOINTS.index("Head"), LABELLED_JOINTS.index("Pelvis")], np.int32)
ELBOWS = np.array([JOINT_INDEX["ElbowL"], JOINT_INDEX["ElbowR"]])
ELBOW_BONES = np.array([BONE_TO["ElbowL"], BONE_TO["ElbowR"]])


# --------------------------------------------------------------------------------------------
# Graph geometry and tree paths


def graph_segments(graph: PaddedGraph):
    """Edge end points (M,3), (M,3) and validity (M,): edge i joins node i to its parent; a real
    node without a parent (the root) is a zero-length segment, so a one-node graph still attracts."""
    pos = jnp.asarray(graph.positions)
    parent = jnp.asarray(graph.parent)
    mask = jnp.asarray(graph.mask)
    has_parent = parent >= 0
    b = jnp.where(has_parent[:, None], pos[jnp.clip(parent, 0, None)], pos)
    return pos, b, mask


def dot3(u, v):
    """Dot product over a trailing axis of 3, written out: XLA's CPU reduction over a size-3 axis
    is far slower than three products and two sums."""
    return u[..., 0] * v[..., 0] + u[..., 1] * v[..., 1] + u[..., 2] * v[..., 2]


def norm3(v):
    return jnp.sqrt(dot3(v, v))


def argmin_last(x):
    """argmin over the last axis as min + compare + max: XLA's CPU argmin (a variadic reduce) costs
    more than the distances it reduces. Ties go to the highest index."""
    hit = x == jnp.min(x, axis=-1, keepdims=True)
    iota = jnp.arange(x.shape[-1], dtype=jnp.float32)
    return jnp.max(jnp.where(hit, iota, -1.0), axis=-1).astype(jnp.int32).clip(0)


def root_paths(parent, mask, nodes):
    """(len(nodes), M) bool: node i lies on the path from ``nodes[k]`` up to the root (itself
    included). Pointer doubling on bit sets: after step k every node holds the set of its
    ancestors less than 2^k levels up, so log2(M) steps cover any tree (not one per level)."""
    m = parent.shape[0]
    words = (m + 31) // 32
    idx = jnp.arange(m, dtype=jnp.uint32)
    own = jnp.where(
        jnp.arange(words, dtype=jnp.uint32)[None, :] == (idx // 32)[:, None],
        jnp.left_shift(jnp.uint32(1), idx % 32)[:, None],
        jnp.uint32(0),
    )  # (M, words)
    up = jnp.where(mask & (parent >= 0), parent, -1)

    def double(_, state):
        anc, up = state
        has = up >= 0
        upc = jnp.clip(up, 0, None)
        return anc | jnp.where(has[:, None], anc[upc], jnp.uint32(0)), jnp.where(has, up[upc], -1)

    # A loop, not unrolled: fused, XLA re-evaluates the whole chain of gathers per element.
    anc, _ = jax.lax.fori_loop(0, max(1, int(np.ceil(np.log2(m)))), double, (own, up))
    rows = anc[nodes][:, idx // 32]  # (len(nodes), M) the word holding each node's bit
    return (jnp.right_shift(rows, (idx % 32)[None, :]) & 1).astype(bool) & mask[None, :]


def label_paths(graph: PaddedGraph, labels):
    """(7, M) bool: the nodes on the path from each label's node (the node nearest the label) up
    to the root."""
    pos = jnp.asarray(graph.positions)
    mask = jnp.asarray(graph.mask)
    d2 = sum((labels[:, k][:, None] - pos[:, k][None, :]) ** 2 for k in range(3))  # (7, M)
    nodes = argmin_last(jnp.where(mask[None, :], d2, jnp.inf))
    return root_paths(jnp.asarray(graph.parent), mask, nodes)


def edge_lengths(graph: PaddedGraph):
    """(M,) length of each edge (node i to its parent); 0 for the root and padding."""
    a, b, valid = graph_segments(graph)
    return norm3(b - a) * valid


# --------------------------------------------------------------------------------------------
# Input checks of the entry points


@functools.lru_cache(maxsize=32)
def template_lengths(template: Template) -> Array:
    """The template's bone lengths (14,) float32. Templates are immutable and hashed by identity:
    each is converted once, not on every frame."""
    return jnp.asarray(template.bone_lengths, jnp.float32)


@functools.lru_cache(maxsize=32)
def template_rest(template: Template) -> Array:
    """The template's rest pose (15, 3) float32, converted once per template."""
    return jnp.asarray(template.rest_positions, jnp.float32)


def bone_lengths_of(template, name="template") -> Array | np.ndarray:
    """Bone lengths (14,) of a Template, or a checked array of them."""
    if isinstance(template, Template):
        return template_lengths(template)
    shape = getattr(template, "shape", None)
    lengths = template if shape is not None else np.asarray(template, np.float32)
    if lengths.shape != (N_BONES,):
        raise InputError(f"{name}: expected a Template or {N_BONES} bone lengths, got {describe_array(template)}")
    return lengths


def check_array(x, shape, name, lead: int = 0, dtype=None) -> np.ndarray | Array:
    """``x`` as an array of ``lead`` leading axes then ``shape``, float (or bool with ``dtype=bool``)."""
    arr = x if hasattr(x, "shape") and hasattr(x, "dtype") else np.asarray(x)
    want_bool = dtype is bool
    if arr.ndim != lead + len(shape) or tuple(arr.shape[lead:]) != shape or (arr.dtype == bool) != want_bool:
        dims = ",".join(["F"] * lead + [str(n) for n in shape])
        raise InputError(f"{name}: expected {'bool' if want_bool else 'float'}[{dims}], got {describe_array(x)}")
    return arr


_ALL_LABELS: list = []  # lazily created constant mask (creating jax arrays at import is avoided)


def mask_or_default(label_mask, lead: tuple = ()):
    """The checked label mask (..., 7), or all labels known."""
    if label_mask is not None:
        return check_array(label_mask, (N_LABELS,), "label_mask", len(lead), bool)
    if lead:
        return jnp.ones(lead + (N_LABELS,), bool)
    if not _ALL_LABELS:
        _ALL_LABELS.append(jnp.ones(N_LABELS, bool))
    return _ALL_LABELS[0]


def check_graph(graph, lead: int = 0, name: str = "graph"):
    """Raise unless ``graph`` is a PaddedGraph of positions (..., M, 3) and matching fields."""
    if not isinstance(graph, PaddedGraph):
        raise InputError(f"{name}: expected a PaddedGraph, got {type(graph).__name__}")
    pos = graph.positions
    if getattr(pos, "ndim", None) != lead + 2 or pos.shape[-1] != 3:
        raise InputError(f"{name}.positions: expected float[{'F,' * lead}M,3], got {describe_array(pos)}")
    for field in ("parent", "mask", "radius"):
        arr = getattr(graph, field)
        if tuple(getattr(arr, "shape", ())) != tuple(pos.shape[:-1]):
            raise InputError(f"{name}.{field}: expected shape {tuple(pos.shape[:-1])}, got {describe_array(arr)}")


def init_inputs(labelled, label_mask, template, left_axis, shoulder_axis=None):
    """The initialisation's checked inputs: labelled (7, 3), mask (7,), the template's rest pose,
    the left axis (zeros when not given: the torso then follows the labels) and the shoulders' axis
    (zeros when not given: the shoulders turn with the torso)."""
    labelled = check_array(labelled, (N_LABELS, 3), "labelled")
    mask = mask_or_default(label_mask)
    if not isinstance(template, Template):
        raise InputError(f"template: expected a Template, got {type(template).__name__}")
    left = np.zeros(3, np.float32) if left_axis is None else check_array(left_axis, (3,), "left_axis")
    shoulders = np.zeros(3, np.float32) if shoulder_axis is None else check_array(shoulder_axis, (3,), "shoulder_axis")
    return labelled, mask, template_rest(template), left, shoulders
