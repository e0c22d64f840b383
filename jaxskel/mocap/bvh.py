"""Biovision hierarchy files (``.bvh``): reading, writing, forward kinematics, and ASF/AMC -> BVH.

BVH files are y up by custom; :func:`bvh_forward_kinematics` converts them to the package's frame
(metres, z up) like the ASF positions.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from jaxtyping import Float

from jaxskel.errors import InputError, ParseError
from jaxskel.mocap._text import floats, is_count, read_lines
from jaxskel.mocap.amc import Motion
from jaxskel.mocap.asf import AXIS_ORDERS, AsfBone, AsfSkeleton
from jaxskel.mocap.fk import Y_UP_TO_Z_UP, asf_fk, elementary

_BVH_CHANNELS = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
_CANONICAL_CHANNEL = {c.upper(): c for c in _BVH_CHANNELS}
# Deeper hierarchies than this are refused (human skeletons are about 10 deep); the reader recurses.
MAX_BVH_DEPTH = 200


@dataclasses.dataclass(frozen=True, eq=False)
class BvhMotion:
    """A BVH file: joint tree, offsets and channels, and the frames' channel values.

    Joints are in file order (the root first); each End Site is a joint of its own named
    ``"<parent>_end"`` with ``end_site`` True and no channels. ``offsets (P, 3)`` in file units,
    ``channels`` per joint (canonical names such as ``"Zrotation"``), ``values (F, D)`` the frames
    (rotations in degrees, positions in file units), ``frame_time`` in seconds.
    """

    names: tuple[str, ...]
    parents: tuple[int, ...]
    offsets: Float[np.ndarray, "P 3"]
    channels: tuple[tuple[str, ...], ...]
    values: Float[np.ndarray, "F D"]
    frame_time: float | int
    end_site: tuple[bool, ...] = ()
    path: str | None = None

    def __post_init__(self):
        n = len(self.names)
        offsets = np.array(self.offsets, dtype=np.float64)
        values = np.array(self.values, dtype=np.float64)  # a copy: the caller keeps a writable array
        end_site = self.end_site or (False,) * n
        if len(self.parents) != n or len(self.channels) != n or len(end_site) != n or offsets.shape != (n, 3):
            raise InputError(f"BvhMotion: expected names, parents, channels, end_site and offsets for {n} joints")
        if any(not (-1 <= p < i) for i, p in enumerate(self.parents)) or self.parents[0] != -1:
            raise InputError(
                f"BvhMotion.parents: expected -1 for joint 0 and each parent before its child, got {self.parents}"
            )
        for name, chans in zip(self.names, self.channels):
            bad = [c for c in chans if c not in _BVH_CHANNELS]
            if bad:
                raise InputError(f"BvhMotion.channels of '{name}': expected names among {_BVH_CHANNELS}, got {bad}")
        width = sum(len(c) for c in self.channels)
        if values.ndim != 2 or values.shape[1] != width:
            raise InputError(f"BvhMotion.values: expected (F, {width}), got {values.shape}")
        if not self.frame_time > 0:
            raise InputError(f"BvhMotion.frame_time: expected > 0 s, got {self.frame_time}")
        offsets.setflags(write=False)
        values.setflags(write=False)
        object.__setattr__(self, "offsets", offsets)
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "end_site", tuple(end_site))
        object.__setattr__(self, "frame_time", float(self.frame_time))

    @property
    def n_frames(self) -> int:
        return int(self.values.shape[0])


# ----------------------------------------------------------------------------------------------
# Reading


def read_bvh(path: str | Path) -> BvhMotion:
    """Read a BVH file (one ROOT; channel names case-insensitive). Raises ParseError on bad content."""
    lines = read_lines(path)
    tokens = _Tokens(path, lines)
    tree = _Hierarchy(tokens)
    tokens.take("HIERARCHY")
    tokens.take("ROOT")
    root_name, root_line = tokens.take()
    tree.joint(-1, False, root_name, root_line)
    n_frames, frame_time, time_line = _motion_header(tokens)
    width = sum(len(c) for c in tree.channels)
    values = _frames(path, lines, tokens.next_line(), width, n_frames, time_line)
    return BvhMotion(
        tuple(tree.names),
        tuple(tree.parents),
        np.array(tree.offsets),
        tuple(tree.channels),
        values,
        frame_time,
        tuple(tree.end_site),
        str(path),
    )


class _Tokens:
    """The whitespace-separated tokens of a BVH file with their 1-based lines, read in turn."""

    def __init__(self, path, lines: list[str]):
        self.path, self.n_lines = path, len(lines)
        self.tokens = [(tok, n) for n, raw in enumerate(lines, 1) for tok in raw.split()]
        self.pos = 0

    def take(self, expected: str | None = None) -> tuple[str, int]:
        """The next token and its line; ``expected`` (compared case-insensitively) or ParseError."""
        if self.pos >= len(self.tokens):
            raise ParseError(
                self.path,
                f"unexpected end of file{'' if expected is None else f', expected {expected!r}'}",
                self.n_lines,
            )
        tok, n = self.tokens[self.pos]
        if expected is not None and tok.upper() != expected.upper():
            raise ParseError(self.path, f"expected {expected!r}, got {tok!r}", n)
        self.pos += 1
        return tok, n

    def peek_is(self, keyword: str) -> bool:
        return self.pos < len(self.tokens) and self.tokens[self.pos][0].upper() == keyword

    def next_line(self) -> int:
        """The line of the next token (one past the end of the file when none is left)."""
        return self.tokens[self.pos][1] if self.pos < len(self.tokens) else self.n_lines + 1


class _Hierarchy:
    """The joints of a BVH HIERARCHY in file order, End Sites included."""

    def __init__(self, tokens: _Tokens):
        self.tokens, self.path = tokens, tokens.path
        self.names: list[str] = []
        self.parents: list[int] = []
        self.offsets: list[tuple[float, ...]] = []
        self.channels: list[tuple[str, ...]] = []
        self.end_site: list[bool] = []
        self.joint_lines: dict[str, int] = {}

    def joint(self, parent: int, is_end: bool, name: str, line: int, depth: int = 0) -> None:
        """Read one joint's block (after its name), its children's recursively."""
        path, take = self.path, self.tokens.take
        if depth > MAX_BVH_DEPTH:
            raise ParseError(
                path, f"joint {name!r}: expected a hierarchy at most {MAX_BVH_DEPTH} joints deep, got deeper", line
            )
        if not is_end:
            if name in self.joint_lines:
                raise ParseError(
                    path,
                    f"joint name {name!r}: expected unique joint names, got it again (first at line {self.joint_lines[name]})",
                    line,
                )
            self.joint_lines[name] = line
        index = len(self.names)
        self.names.append(name)
        self.parents.append(parent)
        self.end_site.append(is_end)
        take("{")
        take("OFFSET")
        values = [take() for _ in range(3)]
        self.offsets.append(floats(path, [v for v, _ in values], 3, "OFFSET", values[0][1]))
        self.channels.append(() if is_end or not self.tokens.peek_is("CHANNELS") else self._channels())
        while True:
            tok, n = take()
            key = tok.upper()
            if key == "}":
                return
            if is_end:
                raise ParseError(path, f"End Site: expected '}}', got {tok!r}", n)
            if key == "JOINT":
                child, child_line = take()
                self.joint(index, False, child, child_line, depth + 1)
            elif key == "END":
                take("Site")
                self.joint(index, True, f"{self.names[index]}_end", n, depth + 1)
            else:
                raise ParseError(path, f"expected JOINT, End Site or '}}', got {tok!r}", n)

    def _channels(self) -> tuple[str, ...]:
        """``CHANNELS n name...`` with canonical names."""
        take = self.tokens.take
        take()
        count, n = take()
        if not is_count(count):
            raise ParseError(self.path, f"CHANNELS: expected a count, got {count!r}", n)
        found = []
        for _ in range(int(count)):
            tok, n = take()
            canon = _CANONICAL_CHANNEL.get(tok.upper())
            if canon is None:
                raise ParseError(self.path, f"CHANNELS: expected names among {_BVH_CHANNELS}, got {tok!r}", n)
            found.append(canon)
        return tuple(found)


def _motion_header(tokens: _Tokens) -> tuple[int, float, int]:
    """``MOTION Frames: n Frame Time: t``: the frame count, the frame time (s) and its line."""
    path, take = tokens.path, tokens.take
    take("MOTION")
    take("Frames:")
    count, n = take()
    if not is_count(count):
        raise ParseError(path, f"Frames: expected a frame count, got {count!r}", n)
    n_frames = int(count)
    take("Frame")
    _, time_line = take("Time:")
    (frame_time,) = floats(path, [take()[0]], 1, "Frame Time", time_line)
    if frame_time <= 0:
        raise ParseError(path, f"Frame Time: expected > 0 s, got {frame_time}", time_line)
    return n_frames, frame_time, time_line


def _frames(path, lines: list[str], first: int, width: int, n_frames: int, time_line: int) -> np.ndarray:
    """(F, D) values of the frame lines from line ``first`` on, each of ``width`` finite numbers."""
    rows = [(n, raw.split()) for n, raw in enumerate(lines[first - 1 :], first) if raw.strip()]
    for n, row in rows:
        if len(row) != width:
            raise ParseError(path, f"frame line: expected {width} values, got {len(row)}", n)
    if len(rows) != n_frames:
        raise ParseError(path, f"'Frames: {n_frames}' but {len(rows)} frame lines", rows[-1][0] if rows else time_line)
    try:
        values = np.array([row for _, row in rows], dtype=np.float64).reshape(n_frames, width)
    except ValueError:
        for n, row in rows:
            try:
                [float(v) for v in row]
            except ValueError:
                raise ParseError(path, f"frame line: expected numbers, got {' '.join(row)[:60]!r}", n) from None
        raise
    bad_rows = np.flatnonzero(~np.all(np.isfinite(values), axis=1))
    if bad_rows.size:
        n, row = rows[bad_rows[0]]
        raise ParseError(path, f"frame line: expected finite numbers, got {' '.join(row)[:60]!r}", n)
    return values


# ----------------------------------------------------------------------------------------------
# Writing


def write_bvh(path: str | Path, bvh: BvhMotion) -> None:
    """Write ``bvh`` as a BVH text file (numbers with full double precision)."""
    children: dict[int, list[int]] = {}
    for i, p in enumerate(bvh.parents):
        children.setdefault(p, []).append(i)
    out = ["HIERARCHY"]

    def fmt(values) -> str:
        return " ".join(repr(float(v)) for v in values)

    def emit(i: int, depth: int) -> None:
        pad = "  " * depth
        if bvh.end_site[i]:
            out.append(f"{pad}End Site")
        else:
            out.append(f"{pad}{'ROOT' if bvh.parents[i] < 0 else 'JOINT'} {bvh.names[i]}")
        out.append(pad + "{")
        out.append(f"{pad}  OFFSET {fmt(bvh.offsets[i])}")
        if not bvh.end_site[i]:
            out.append(f"{pad}  CHANNELS {len(bvh.channels[i])} {' '.join(bvh.channels[i])}".rstrip())
        for c in children.get(i, []):
            emit(c, depth + 1)
        out.append(pad + "}")

    emit(0, 0)
    out += ["MOTION", f"Frames: {bvh.n_frames}", f"Frame Time: {bvh.frame_time!r}"]
    out += [fmt(row) for row in bvh.values]
    Path(path).write_text("\n".join(out) + "\n")


# ----------------------------------------------------------------------------------------------
# Forward kinematics and conversion


def bvh_forward_kinematics(
    bvh: BvhMotion, *, length_scale: float | int, up: str = "y"
) -> tuple[Float[np.ndarray, "F P 3"], tuple[str, ...]]:
    """World positions (F, P, 3) of every BVH joint and End Site, metres, z up, and their names.

    ``length_scale``: metres per BVH length unit (0.01 for centimetres, 0.0254 for inches,
    :data:`~jaxskel.mocap.CMU_LENGTH_SCALE` for BVH conversions that keep CMU's ASF units). ``up``:
    the file's up axis, ``"y"`` (the BVH custom and CMU conversions; converted by (x, y, z) ->
    (x, -z, y)) or ``"z"`` (kept). Each joint's rotation channels are composed in their listed
    order (``Zrotation Xrotation Yrotation``: ``R = Rz Rx Ry``); position channels are added to the
    joint's OFFSET in its parent's frame.
    """
    if not length_scale > 0:
        raise InputError(f"length_scale: expected metres per BVH unit > 0, got {length_scale}")
    if up not in ("y", "z"):
        raise InputError(f"up: expected 'y' or 'z', got {up!r}")
    n_frames, n_joints = bvh.n_frames, len(bvh.names)
    positions = np.empty((n_frames, n_joints, 3))
    rots = np.empty((n_frames, n_joints, 3, 3))
    column = 0
    for j in range(n_joints):
        chans = bvh.channels[j]
        vals = bvh.values[:, column : column + len(chans)]
        column += len(chans)
        local_t = np.broadcast_to(bvh.offsets[j], (n_frames, 3)).copy()
        rot = np.broadcast_to(np.eye(3), (n_frames, 3, 3))
        for k, c in enumerate(chans):
            axis = "xyz".index(c[0].lower())
            if c.endswith("position"):
                local_t[:, axis] += vals[:, k]
            else:
                rot = rot @ elementary(c[0].lower(), np.deg2rad(vals[:, k]))
        p = bvh.parents[j]
        if p < 0:
            positions[:, j], rots[:, j] = local_t, rot
        else:
            positions[:, j] = positions[:, p] + (rots[:, p] @ local_t[..., None])[..., 0]
            rots[:, j] = rots[:, p] @ rot
    positions *= length_scale
    if up == "y":
        positions = positions @ Y_UP_TO_Z_UP.T
    return positions, bvh.names


def asf_to_bvh(
    skeleton: AsfSkeleton, motion: Motion, *, length_scale: float | int = 0.01, rotation_order: str = "ZXY"
) -> BvhMotion:
    """The same motion as a BVH hierarchy (y up, like the ASF), for :func:`write_bvh`.

    One BVH joint per ASF bone, placed at the bone's base (its parent's tip), with rest axes parallel
    to the ASF's global frame, so a joint's BVH rotation is the bone's ``C M C^-1``; a leaf bone's
    tip is an End Site. The root is a joint named ``"root"`` with position channels.
    ``length_scale``: metres per BVH unit of the output (default 0.01: centimetres).
    ``rotation_order``: the rotation channel order (``"ZXY"``: ``Zrotation Xrotation Yrotation``).
    """
    from scipy.spatial.transform import Rotation

    if rotation_order.upper() not in AXIS_ORDERS:
        raise InputError(f"rotation_order: expected a permutation of XYZ, got {rotation_order!r}")
    if not length_scale > 0:
        raise InputError(f"length_scale: expected metres per BVH unit > 0, got {length_scale}")
    order = rotation_order.upper()
    rot_channels = tuple(f"{a}rotation" for a in order)
    tips, rots = asf_fk(skeleton, motion)
    slot = {"root": 0} | {b.name: i + 1 for i, b in enumerate(skeleton.bones)}

    def euler(local: np.ndarray) -> np.ndarray:  # intrinsic, listed order = matrix product order
        return Rotation.from_matrix(local).as_euler(order, degrees=True)

    names, parents, offsets, channels, end_site, columns = (
        ["root"],
        [-1],
        [np.zeros(3)],
        [("Xposition", "Yposition", "Zposition") + rot_channels],
        [False],
        [],
    )
    columns.append(np.concatenate([tips[:, 0] / length_scale, euler(rots[:, 0])], axis=1))

    def emit(bone: AsfBone, parent_joint: int) -> None:
        me = len(names)
        names.append(bone.name)
        parents.append(parent_joint)
        end_site.append(False)
        parent_bone = None if bone.parent == "root" else skeleton.bone(bone.parent)
        offsets.append(
            np.zeros(3)
            if parent_bone is None
            else parent_bone.length * np.asarray(parent_bone.direction) / length_scale
        )
        channels.append(rot_channels)
        p, i = slot[bone.parent], slot[bone.name]
        local = np.swapaxes(rots[:, p], -1, -2) @ rots[:, i]
        columns.append(euler(local))
        kids = [b for b in skeleton.bones if b.parent == bone.name]
        for kid in kids:
            emit(kid, me)
        if not kids:
            names.append(f"{bone.name}_end")
            parents.append(me)
            end_site.append(True)
            offsets.append(bone.length * np.asarray(bone.direction) / length_scale)
            channels.append(())

    for bone in skeleton.bones:
        if bone.parent == "root":
            emit(bone, 0)
    return BvhMotion(
        tuple(names),
        tuple(parents),
        np.array(offsets),
        tuple(channels),
        np.concatenate(columns, axis=1),
        1.0 / motion.frame_rate,
        tuple(end_site),
    )
