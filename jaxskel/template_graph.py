"""The template graph G' of the end-node matching (paper §3.2, eqs. 1 and 5) and its scale.

:func:`template_descriptors` turns a :class:`~jaxskel.skeleton.Template` into
:class:`TemplateDescriptors`: ``D'`` between the template's five end joints, the DTW rows, eq. 5's
``F_G'(Neck)`` and ``F_G'(Pelvis)``, and the lengths the left/right rule reads. :func:`graph_scale`
and :func:`scale_template` are the scale normalisation (``MatchOptions.normalize_scale``), an
addition to the paper: the template resized to the graph's head-to-foot length.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from jaxskel.errors import InputError
from jaxskel.geodesic import Geodesics
from jaxskel.skeleton import END_JOINTS, JOINT_INDEX, Template


class TemplateDescriptors(NamedTuple):
    """The template graph G' of a :class:`~jaxskel.skeleton.Template` (a pytree of float32 arrays).

    ``distances`` (5, 5): geodesic distances between :data:`END_JOINTS` (in that order, metres).
    ``order`` (5,): END_JOINTS indices in ascending distance to the Head (the sort of §3.2).
    ``rows`` (5, 5): row ``j`` = the DTW sequence of joint ``END_JOINTS[j]``: its distances to the end
    joints taken in ``order`` (so ``D'`` of eq. 1 is ``rows[order]``). ``interior`` (2, 5): F_G'(Neck)
    and F_G'(Pelvis) of eq. 5 (distances to the END_JOINTS). For the left/right rule (metres, see
    :func:`jaxskel.sides.interior_and_sides`): ``shoulder_offset`` Neck-to-shoulder and ``hip_offset``
    Pelvis-to-hip bone lengths; ``leg_marks`` (3,) the distances up a foot branch from its end node
    to the ankle, knee and hip (foot length, knee-to-foot, hip-to-foot).
    """

    distances: Float[Array, "5 5"]
    order: Int[Array, 5]
    rows: Float[Array, "5 5"]
    interior: Float[Array, "2 5"]
    shoulder_offset: Float[Array, ""]
    hip_offset: Float[Array, ""]
    leg_marks: Float[Array, 3]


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
    where the volume splits, never through a neck or pelvis joint off to the side, so the bone
    paths make D' too long for every pair involving a hand. (Distances involving a hand are often
    shorter still: an arm held against the body merges with it and the graph cuts across; no
    template can model that.) F_G'(Neck) and F_G'(Pelvis) of eq. 5 are measured the
    same way (the neck or pelvis joint to each end joint's anchor, straight, then its chain).

    ``head_offset``, ``hand_offset``, ``foot_offset`` (metres, default 0): how far the graph's end
    nodes lie beyond the template's Head, hand and foot joints along the body, added to every
    geodesic distance from those joints. Use them when the joints are not where a voxel graph ends:
    e.g. a Head joint at the centre of the head while the graph's root is the crown, or a straight
    knee-to-toe bone while the graph bends at the ankle. ``foot_length`` (metres; default
    ``FOOT_LENGTH_PER_STATURE`` x the mean Head-to-foot distance): ankle to the foot's end node along
    the graph, for the left/right rule (see :func:`jaxskel.sides.interior_and_sides`); it need not be exact.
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
    distances = _template_distances(template, paths, END_JOINTS) + (offsets[:, None] + offsets[None, :]) * (
        1.0 - np.eye(len(ends))
    )
    if np.any(distances < 0):
        raise InputError(
            f"head_offset, hand_offset, foot_offset: the offsets {offsets[[0, 1, 3]]} make distances negative"
        )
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
        raise InputError(
            f"foot_length: expected a positive length in metres below the knee-to-foot length {knee_to_foot:.3f}, got {foot_length}"
        )
    f32 = functools.partial(jnp.asarray, dtype=jnp.float32)
    return TemplateDescriptors(
        distances=f32(distances),
        order=jnp.asarray(order, jnp.int32),
        rows=f32(distances[:, order]),
        interior=f32(interior),
        shoulder_offset=f32(0.5 * (bone("Neck", "ShoulderL") + bone("Neck", "ShoulderR"))),
        hip_offset=f32(0.5 * (bone("Pelvis", "HipL") + bone("Pelvis", "HipR"))),
        leg_marks=f32(
            [foot_length, knee_to_foot, knee_to_foot + bone("HipL", "KneeL") / 2 + bone("HipR", "KneeR") / 2]
        ),
    )


def graph_scale(
    geodesics: Geodesics,
    template: TemplateDescriptors,
    bounds: tuple[float | Float[ArrayLike, ""], float | Float[ArrayLike, ""]] | Float[ArrayLike, 2],
) -> Float[Array, ""]:
    """How much larger the graph is than the template: the farthest end node's distance to the
    root over the template's Head-to-foot distance, clipped to ``bounds``.

    Geodesic lengths do not change with the pose, but a jagged graph is longer than the skeleton
    it follows and a subject's template is only roughly right; one factor corrects both.

    Arguments:
        geodesics: the graph's :class:`~jaxskel.geodesic.Geodesics`.
        template: the template graph G'.
        bounds: (low, high) limits of the scale (``MatchOptions.scale_bounds``), so that a graph
            without feet (its farthest end node then a hand) is not shrunk to nonsense.

    Returns:
        The scale, a float32 scalar (1 for a graph without end nodes, before clipping).
    """
    return scale_from_reach(geodesics.depth[jnp.maximum(geodesics.end_nodes, 0)], geodesics.end_mask, template, bounds)


def scale_from_reach(
    reach: Float[ArrayLike, N],
    mask: Bool[ArrayLike, N],
    template: TemplateDescriptors,
    bounds: tuple[float | Float[ArrayLike, ""], float | Float[ArrayLike, ""]] | Float[ArrayLike, 2],
) -> Float[Array, ""]:
    """The scale of :func:`graph_scale` from the distances ``reach`` (N,) of the end nodes (``mask``)
    to the node taken for the head (traceable)."""
    farthest = jnp.max(jnp.where(mask, reach, 0.0))
    ratio = farthest / jnp.maximum(jnp.max(template.rows[0]), 1e-6)  # 1e-6: no division by zero
    # ``bounds`` is two scalars or a (2,) array (mypy reads Float[ArrayLike, 2] as any ArrayLike, scalars too).
    return jnp.clip(jnp.where(farthest > 0, ratio, 1.0), *bounds).astype(jnp.float32)  # type: ignore[misc]


def scale_template(template: TemplateDescriptors, scale) -> TemplateDescriptors:
    """The template with every length multiplied by ``scale``."""
    return template._replace(
        distances=template.distances * scale,
        rows=template.rows * scale,
        interior=template.interior * scale,
        shoulder_offset=template.shoulder_offset * scale,
        hip_offset=template.hip_offset * scale,
        leg_marks=template.leg_marks * scale,
    )
