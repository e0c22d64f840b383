"""Forward kinematics of ASF/AMC motion for all frames at once, and the y-up -> z-up conversion.

Acclaim conventions (see :mod:`jaxskel.mocap.asf` for the skeleton's):

- The AMC angles of a bone's ``dof`` give ``M``, applied in dof order (``rx ry rz``:
  ``M = Rz Ry Rx``). The bone's rotation relative to its parent is ``L = C M C^-1`` (``C`` of its
  ``axis``) and its global rotation ``G = G_parent L``; its tip is
  ``tip_parent + length * G direction`` (its base is its parent's tip; the root's children start at
  the root position).
- Root: translation channels give the root position absolutely (components without a channel keep
  the ASF ``position``); rotation channels are applied in their order, about the axes of the root
  ``orientation`` (itself in the root ``axis`` order): ``G_root = C_root M_root C_root^-1``.

Positions come out in the package's frame: metres, z up, converted by :data:`Y_UP_TO_Z_UP`.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Float

from jaxskel.mocap.amc import Motion, check_channels, zero_motion
from jaxskel.mocap.asf import TRANSLATION_DOFS, AsfSkeleton, topological_order

# ASF/BVH y-up -> package z-up: (x, y, z) -> (x, -z, y). det = +1.
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


# ----------------------------------------------------------------------------------------------
# Rotations


def elementary(axis: str, radians: np.ndarray) -> np.ndarray:
    """(F, 3, 3) rotations by ``radians`` (F,) about the x, y or z axis."""
    c, s = np.cos(radians), np.sin(radians)
    one, zero = np.ones_like(c), np.zeros_like(c)
    rows = {
        "x": ((one, zero, zero), (zero, c, -s), (zero, s, c)),
        "y": ((c, zero, s), (zero, one, zero), (-s, zero, c)),
        "z": ((c, -s, zero), (s, c, zero), (zero, zero, one)),
    }[axis]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def applied_in_order(axes: str, degrees: np.ndarray) -> np.ndarray:
    """(F, 3, 3) = R_last ... R_2 R_1: the elementary rotations of ``axes`` applied first to last.

    ``degrees`` is (F, len(axes)).
    """
    rot = np.broadcast_to(np.eye(3), (degrees.shape[0], 3, 3))
    for k, axis in enumerate(axes):
        rot = elementary(axis, np.deg2rad(degrees[:, k])) @ rot
    return rot


def axis_matrix(angles_deg, order: str) -> np.ndarray:
    """C of an ASF ``axis`` (values given as x y z, applied in ``order``)."""
    angles = dict(zip("XYZ", angles_deg))
    return applied_in_order(order.lower(), np.array([[angles[a] for a in order]]))[0]


# ----------------------------------------------------------------------------------------------
# Forward kinematics


def asf_fk(skeleton: AsfSkeleton, motion: Motion) -> tuple[np.ndarray, np.ndarray]:
    """Tips (F, P, 3) and global rotations (F, P, 3, 3) in the ASF's y-up frame, metres."""
    check_channels(skeleton, motion)
    values = motion.values
    n_frames = motion.n_frames
    cols: dict[str, list[int]] = {}
    for k, (b, _) in enumerate(motion.channels):
        cols.setdefault(b, []).append(k)

    root_cols = cols.get("root", [])
    translation = np.broadcast_to(np.asarray(skeleton.root_position), (n_frames, 3)).copy()
    rot_axes, rot_cols = "", []
    for k, d in zip(root_cols, skeleton.root_order):
        if d in TRANSLATION_DOFS:
            translation[:, TRANSLATION_DOFS.index(d)] = values[:, k]
        else:
            rot_axes += d[1]
            rot_cols.append(k)
    c_root = axis_matrix(skeleton.root_orientation, skeleton.root_axis)
    root_rot = c_root @ applied_in_order(rot_axes, values[:, rot_cols]) @ c_root.T

    n_points = len(skeleton.bones) + 1
    tips = np.empty((n_frames, n_points, 3))
    rots = np.empty((n_frames, n_points, 3, 3))
    tips[:, 0], rots[:, 0] = translation, root_rot
    slot = {"root": 0} | {b.name: i + 1 for i, b in enumerate(skeleton.bones)}
    for i in topological_order(skeleton.bones):
        bone = skeleton.bones[i]
        parent = slot[bone.parent]
        if bone.dof:
            c = axis_matrix(bone.axis, bone.axis_order)
            local = c @ applied_in_order("".join(d[1] for d in bone.dof), values[:, cols[bone.name]]) @ c.T
            rots[:, i + 1] = rots[:, parent] @ local
        else:
            rots[:, i + 1] = rots[:, parent]
        offset = bone.length * np.asarray(bone.direction)
        tips[:, i + 1] = tips[:, parent] + rots[:, i + 1] @ offset
    return tips, rots


def forward_kinematics(skeleton: AsfSkeleton, motion: Motion) -> tuple[Float[np.ndarray, "F P 3"], tuple[str, ...]]:
    """World positions of the root and of every bone's tip, for all frames (vectorised over frames).

    Returns ``positions (F, P, 3)`` float64 in metres, z up (CMU's floor y = 0 is z = 0), and
    ``names``: ``"root"`` then the ASF bones in file order (see the module docstring for the
    conventions).
    """
    tips, _ = asf_fk(skeleton, motion)
    return tips @ Y_UP_TO_Z_UP.T, skeleton.point_names


def rest_positions(skeleton: AsfSkeleton) -> tuple[Float[np.ndarray, "P 3"], tuple[str, ...]]:
    """Positions (P, 3) of the zero pose (z up, metres) and their names."""
    positions, names = forward_kinematics(skeleton, zero_motion(skeleton))
    return positions[0], names
