"""The estimated joint set, its tree, and the template skeleton that later stages fit.

Left and right are the subject's own (CMU's ``l``/``r`` prefixes).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from jaxtyping import Float

from jaxskel.errors import InputError

JOINTS: tuple[str, ...] = (
    "Head",
    "Neck",
    "Pelvis",
    "ShoulderL",
    "ShoulderR",
    "ElbowL",
    "ElbowR",
    "HandL",
    "HandR",
    "HipL",
    "HipR",
    "KneeL",
    "KneeR",
    "FootL",
    "FootR",
)
JOINT_INDEX: dict[str, int] = {name: i for i, name in enumerate(JOINTS)}

# Parent of each joint in the skeleton tree, rooted at the pelvis.
PARENT: dict[str, str | None] = {
    "Pelvis": None,
    "Neck": "Pelvis",
    "Head": "Neck",
    "ShoulderL": "Neck",
    "ElbowL": "ShoulderL",
    "HandL": "ElbowL",
    "ShoulderR": "Neck",
    "ElbowR": "ShoulderR",
    "HandR": "ElbowR",
    "HipL": "Pelvis",
    "KneeL": "HipL",
    "FootL": "KneeL",
    "HipR": "Pelvis",
    "KneeR": "HipR",
    "FootR": "KneeR",
}
PARENT_INDEX: np.ndarray = np.array([-1 if p is None else JOINT_INDEX[p] for p in (PARENT[j] for j in JOINTS)])


def _bones_parents_first() -> tuple[tuple[int, int], ...]:
    order, frontier = [], [JOINT_INDEX["Pelvis"]]
    while frontier:
        joint = frontier.pop(0)
        children = [i for i in range(len(JOINTS)) if PARENT_INDEX[i] == joint]
        order += [(joint, c) for c in children]
        frontier += children
    return tuple(order)


# The 14 bones as (parent, child) joint indices, every parent's bone before its children's.
BONES: tuple[tuple[int, int], ...] = _bones_parents_first()

# End nodes of the template graph G' (paper §3.2), in this order everywhere.
END_JOINTS: tuple[str, ...] = ("Head", "HandL", "HandR", "FootL", "FootR")
# Interior nodes found by the descriptors of eqs. 5-6.
INTERIOR_JOINTS: tuple[str, ...] = ("Neck", "Pelvis")
LABELLED_JOINTS: tuple[str, ...] = END_JOINTS + INTERIOR_JOINTS
# Joints the paper's Table 1 scores.
LIMB_JOINTS: tuple[str, ...] = ("FootR", "FootL", "HandR", "HandL")
# Left <-> right partner of each joint (itself for the midline).
MIRROR: dict[str, str] = {
    j: (j[:-1] + {"L": "R", "R": "L"}[j[-1]]) if j[-1] in "LR" and j not in ("Head",) else j for j in JOINTS
}


@dataclasses.dataclass(frozen=True, eq=False)
class Template:
    """A subject's template skeleton: a rest pose of the 15 joints (metres) and its bone lengths.

    Only the bone lengths and the tree matter to matching and fitting; the rest pose is a pose
    with no special meaning (used to initialise joints the labelling does not give).
    """

    rest_positions: np.ndarray  # (15, 3)
    name: str = "template"

    def __post_init__(self):
        rest = np.asarray(self.rest_positions, dtype=np.float64)
        if rest.shape != (len(JOINTS), 3) or not np.all(np.isfinite(rest)):
            raise InputError(f"Template.rest_positions: expected finite ({len(JOINTS)}, 3), got shape {rest.shape}")
        rest.setflags(write=False)
        object.__setattr__(self, "rest_positions", rest)

    @property
    def bone_lengths(self) -> Float[np.ndarray, B]:
        """Length of each bone of :data:`BONES`, metres."""
        parent, child = np.array(BONES).T
        return np.linalg.norm(self.rest_positions[child] - self.rest_positions[parent], axis=-1)

    def geodesic_distances(self) -> Float[np.ndarray, "J J"]:
        """Path lengths along the skeleton tree between every pair of joints."""
        n = len(JOINTS)
        dist = np.full((n, n), np.inf)
        np.fill_diagonal(dist, 0.0)
        for (p, c), length in zip(BONES, self.bone_lengths):
            dist[p, c] = dist[c, p] = length
        for k in range(n):  # Floyd-Warshall on 15 nodes
            dist = np.minimum(dist, dist[:, k : k + 1] + dist[k : k + 1, :])
        return dist

    def with_bone_lengths(self, lengths) -> Template:
        """The same rest directions with other bone lengths (for bone-length estimation)."""
        lengths = np.asarray(lengths, dtype=np.float64)
        if lengths.shape != (len(BONES),) or np.any(lengths <= 0):
            raise InputError(f"lengths: expected {len(BONES)} positive bone lengths, got {lengths}")
        rest = self.rest_positions
        new = rest.copy()
        for (p, c), length in zip(BONES, lengths):  # BONES lists parents before children
            direction = rest[c] - rest[p]
            new[c] = new[p] + direction / np.linalg.norm(direction) * length
        return Template(new, name=self.name)


# ----------------------------------------------------------------------------------------------
# Mapping to CMU motion capture (added with mocap.py)

from jaxskel.mocap import AsfSkeleton, rest_positions  # noqa: E402  (mocap does not import this module)

# The CMU point each joint models: "root" or the TIP of the named ASF bone (see mocap.py). The same
# table serves the template, the ground truth and the figures. End joints must sit where a voxel
# body's limb branches end, because the skeletal graph's end nodes are matched to them:
# - Head: tip of 'head' = top of the head, where the scooping seed (highest voxel) is when upright.
# - Hands: tip of 'lhand' = the knuckles, the end of the solid hand, not the wrist ('lradius' tip):
#   the arm's branch of the voxel graph runs through the wrist to the end of the hand. (The finger
#   tips, 'lfingers', are thin and often lost in a 15 mm carve.)
# - Feet: tip of 'lfoot' = ball of the foot, not the ankle ('ltibia' tip): the leg's branch ends in
#   the foot, which reaches forward from the ankle along the floor.
# - Neck: tip of 'thorax' = base of the neck between the clavicles (start of both clavicles and of
#   the neck chain), where the arms' and head's branches meet the torso's.
# - Pelvis: the root (pelvis centre, between the hip joints).
# - Shoulder: tip of the clavicle (the shoulder joint); Elbow: tip of the humerus; Hip: tip of the
#   hip joint bone (the hip joint centre); Knee: tip of the femur.
CMU_JOINT_MAP: dict[str, str] = {
    "Head": "head",
    "Neck": "thorax",
    "Pelvis": "root",
    "ShoulderL": "lclavicle",
    "ShoulderR": "rclavicle",
    "ElbowL": "lhumerus",
    "ElbowR": "rhumerus",
    "HandL": "lhand",
    "HandR": "rhand",
    "HipL": "lhipjoint",
    "HipR": "rhipjoint",
    "KneeL": "lfemur",
    "KneeR": "rfemur",
    "FootL": "lfoot",
    "FootR": "rfoot",
}


def cmu_joint_indices(names) -> np.ndarray:
    """Index into ``names`` (the point names of forward kinematics) of each of the 15 JOINTS."""
    index = {n: i for i, n in enumerate(names)}
    missing = [CMU_JOINT_MAP[j] for j in JOINTS if CMU_JOINT_MAP[j] not in index]
    if missing:
        raise InputError(f"names: expected CMU point names including {missing}, got {tuple(names)}")
    return np.array([index[CMU_JOINT_MAP[j]] for j in JOINTS])


def cmu_joints(positions: Float[np.ndarray, "*batch P 3"], names) -> Float[np.ndarray, "*batch J 3"]:
    """The 15 joints (in JOINTS order) from forward-kinematics ``positions`` (..., P, 3) and their ``names``."""
    positions = np.asarray(positions)
    if positions.shape[-2] != len(names):
        raise InputError(f"positions: expected {len(names)} points (one per name), got shape {positions.shape}")
    return positions[..., cmu_joint_indices(names), :]


def template_from_positions(positions: Float[np.ndarray, "P 3"], names, name: str = "template") -> Template:
    """A template whose rest pose is one frame of CMU-format points (P, 3), metres."""
    return Template(cmu_joints(np.asarray(positions, dtype=np.float64), names), name=name)


def template_from_asf(skeleton: AsfSkeleton, name: str | None = None) -> Template:
    """The subject's template: its ASF zero pose (the ASF's own bone lengths), mapped by CMU_JOINT_MAP.

    Bones of the template that span one ASF bone (shoulder-elbow, hip-knee, pelvis-hip, neck-shoulder)
    keep their length in every frame; the others span chains with joints in between (spine, neck,
    forearm and hand, shin and foot), so their frame-by-frame distance varies about the zero pose's.
    """
    positions, names = rest_positions(skeleton)
    return template_from_positions(positions, names, name=skeleton.name if name is None else name)


def symmetric_template(centre_and_left: dict[str, tuple], name: str = "template") -> Template:
    """A template from the rest positions (metres) of the centre joints (Head, Neck, Pelvis) and the
    left ones; each right joint is its left joint mirrored in x (the subject faces -y or +y)."""
    positions = dict(centre_and_left)
    for joint, (x, y, z) in centre_and_left.items():
        if joint.endswith("L"):
            positions[joint[:-1] + "R"] = (-x, y, z)
    missing = [j for j in JOINTS if j not in positions]
    if missing:
        raise InputError(f"symmetric_template: expected positions of the centre and left joints, missing {missing}")
    return Template(np.array([positions[j] for j in JOINTS], dtype=np.float64), name=name)


def _is_torso_bone(child: int) -> bool:
    """Neck, head and the girdle bones (neck-shoulder, pelvis-hip) turn little in a real body."""
    name = JOINTS[child]
    return name in ("Neck", "Head") or name[:-1] in ("Shoulder", "Hip")


def random_pose(
    rng: np.random.Generator,
    template: Template,
    limb_angle: tuple[float, float] = (0.0, 1.0),
    torso_angle: tuple[float, float] = (0.0, 0.15),
    floor_shift: float = 0.3,
) -> Float[np.ndarray, "J 3"]:
    """Joints (15, 3) with exactly the template's bone lengths, for synthetic tests and studies.

    Every rest bone direction is turned about a random axis by an angle drawn uniformly from
    ``limb_angle`` (radians, limbs) or ``torso_angle`` (neck, head and girdle bones); the whole body
    is turned about z at random and, with ``floor_shift`` > 0, its pelvis moved on the floor by a
    normal offset of that standard deviation (metres).
    """
    from jaxskel.calib import rodrigues

    rest, lengths = template.rest_positions, template.bone_lengths
    yaw = rodrigues(np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)]))
    joints = np.zeros_like(rest)
    pelvis = JOINT_INDEX["Pelvis"]
    joints[pelvis] = rest[pelvis]
    if floor_shift > 0:
        joints[pelvis] = joints[pelvis] + [*rng.normal(0.0, floor_shift, 2), 0.0]
    for b, (p, c) in enumerate(BONES):
        direction = (rest[c] - rest[p]) / np.linalg.norm(rest[c] - rest[p])
        low, high = torso_angle if _is_torso_bone(c) else limb_angle
        axis = rng.normal(size=3)
        turn = rodrigues(axis * rng.uniform(low, high) / np.linalg.norm(axis))
        joints[c] = joints[p] + lengths[b] * yaw @ turn @ direction
    return joints
