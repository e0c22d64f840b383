"""Motion capture: Acclaim ASF/AMC (CMU) and BVH parsing, and forward kinematics for all frames at once.

World frame of the package: metres, z up, floor at z = 0. ASF/AMC and BVH files are y up; positions
are converted with ``(x, y, z) -> (x, -z, y)`` (a proper rotation of +90 degrees about x, so left
stays left). CMU's own floor is kept: CMU's y = 0 becomes z = 0 (CMU subjects stand on y ~ 0), so
no per-sequence shift is applied.

Acclaim conventions used here (those of CMU's own viewer and of the common ASF/AMC parsers):

- ``:units length L`` means one ASF length unit is ``1/L`` inches, i.e. ``0.0254 / L`` metres (CMU:
  ``L = 0.45``, one unit ~ 5.644 cm). Bone lengths and root translations are in these units.
  ``angle deg|rad`` applies to ``axis``, ``orientation`` and ``limits`` of the ASF.
- A bone's ``direction`` (a unit vector) and ``length`` are given in the global frame of the
  zero pose. Its ``axis a_x a_y a_z ORDER`` gives the rotation ``C`` of the bone's local frame, the
  elementary rotations applied in ``ORDER`` (``XYZ``: about x first, so ``C = Rz Ry Rx``).
- The AMC angles of a bone's ``dof`` give ``M``, applied in dof order (``rx ry rz``:
  ``M = Rz Ry Rx``). The bone's rotation relative to its parent is ``L = C M C^-1`` and its global
  rotation ``G = G_parent L``; its tip is ``tip_parent + length * G direction`` (its base is its
  parent's tip; the root's children start at the root position).
- Root: ``order`` lists the root's AMC channels (CMU: ``TX TY TZ RX RY RZ``). Translation channels
  give the root position absolutely (components without a channel keep the ASF ``position``);
  rotation channels are applied in their order, about the axes of the root ``orientation``
  (itself in the root ``axis`` order): ``G_root = C_root M_root C_root^-1``.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import re
from pathlib import Path

import numpy as np
from jaxtyping import Float

from jaxskel.errors import InputError, ParseError

METRES_PER_INCH = 0.0254
# CMU's ASF length unit (``:units length 0.45``) in metres: (1/0.45) inch.
CMU_LENGTH_SCALE = METRES_PER_INCH / 0.45
CMU_FRAME_RATE = 120.0
# Frame numbers must fit the int64 arrays that check their order (10**18 < 2**63).
MAX_FRAME_DIGITS = 18

# ASF/BVH y-up -> package z-up: (x, y, z) -> (x, -z, y). det = +1.
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

ROTATION_DOFS = ("rx", "ry", "rz")
TRANSLATION_DOFS = ("tx", "ty", "tz")
_AXIS_ORDERS = {"".join(p) for p in itertools.permutations("XYZ")}
_FLOAT = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|[-+]?inf"


# ----------------------------------------------------------------------------------------------
# Data types


@dataclasses.dataclass(frozen=True)
class AsfBone:
    """One ASF bone.

    ``direction`` is a unit vector in the ASF's own (y-up) frame, ``length`` in metres, ``axis`` in
    degrees applied in ``axis_order``, ``dof`` the AMC channels (subset of rx ry rz, in file order),
    ``limits`` one (min, max) pair in degrees per dof (empty when the file gives none), ``parent`` the
    name of the parent bone or ``"root"``.
    """

    name: str
    direction: tuple[float, float, float]
    length: float
    axis: tuple[float, float, float]
    axis_order: str
    dof: tuple[str, ...]
    parent: str
    limits: tuple[tuple[float, float], ...] = ()


@dataclasses.dataclass(frozen=True)
class AsfSkeleton:
    """An Acclaim skeleton: bones in file order plus the root's channels, axis, position and orientation.

    ``name`` is the subject (the file's stem for :func:`read_asf`);
    ``root_order`` are the root's AMC channels in order (lower case, e.g. ``("tx", ..., "rz")``);
    ``root_axis`` the order of the ``root_orientation`` rotations (degrees); ``root_position`` in
    metres (y up, the ASF's frame); ``length_scale`` the metres per ASF length unit that was applied.
    """

    name: str
    bones: tuple[AsfBone, ...]
    root_order: tuple[str, ...] = ("tx", "ty", "tz", "rx", "ry", "rz")
    root_axis: str = "XYZ"
    root_position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    root_orientation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    length_scale: float = CMU_LENGTH_SCALE
    path: str | None = None

    def __post_init__(self):
        names = [b.name for b in self.bones]
        if len(set(names)) != len(names) or "root" in names:
            raise InputError(f"AsfSkeleton.bones: expected unique bone names other than 'root', got {names}")
        known = {"root", *names}
        for bone in self.bones:
            if bone.parent not in known:
                raise InputError(f"AsfSkeleton: bone '{bone.name}' has unknown parent '{bone.parent}'")
        _topological_order(self.bones)  # raises on cycles

    @property
    def bone_names(self) -> tuple[str, ...]:
        return tuple(b.name for b in self.bones)

    @property
    def point_names(self) -> tuple[str, ...]:
        """Names of the points :func:`forward_kinematics` returns: ``"root"``, then each bone's tip."""
        return ("root",) + self.bone_names

    @property
    def channels(self) -> tuple[tuple[str, str], ...]:
        """(bone, dof) of every AMC column: the root's channels, then each bone's dofs in file order."""
        return tuple(("root", d) for d in self.root_order) + tuple((b.name, d) for b in self.bones for d in b.dof)

    def bone(self, name: str) -> AsfBone:
        for b in self.bones:
            if b.name == name:
                return b
        raise InputError(f"bone: expected one of {self.bone_names}, got '{name}'")

    def children(self, name: str) -> tuple[str, ...]:
        return tuple(b.name for b in self.bones if b.parent == name)


@dataclasses.dataclass(frozen=True, eq=False)
class Motion:
    """Joint angles of every frame: ``values (F, D)`` with one column per ``channels`` entry.

    Rotation channels are in degrees, translation channels in metres (y up, the ASF's frame).
    ``channels`` is the skeleton's :attr:`AsfSkeleton.channels`. ``frame_rate`` in frames per second.
    """

    values: Float[np.ndarray, "F D"]
    channels: tuple[tuple[str, str], ...]
    frame_rate: float | int = CMU_FRAME_RATE
    path: str | None = None

    def __post_init__(self):
        values = np.array(self.values, dtype=np.float64)  # a copy: the caller keeps a writable array
        if values.ndim != 2 or values.shape[1] != len(self.channels):
            raise InputError(f"Motion.values: expected (F, {len(self.channels)}), got {values.shape}")
        if not np.all(np.isfinite(values)):
            raise InputError("Motion.values: expected finite values")
        if not self.frame_rate > 0:
            raise InputError(f"Motion.frame_rate: expected > 0 frames/s, got {self.frame_rate}")
        values.setflags(write=False)
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "frame_rate", float(self.frame_rate))

    @property
    def n_frames(self) -> int:
        return int(self.values.shape[0])

    def columns(self, bone: str) -> list[int]:
        """Column indices of ``bone``'s channels (empty for a bone without dofs)."""
        return [i for i, (b, _) in enumerate(self.channels) if b == bone]

    def bone_values(self, bone: str) -> Float[np.ndarray, "F K"]:
        """``(F, ndof)`` values of one bone, in its dof order."""
        return self.values[:, self.columns(bone)]

    def select(self, frames) -> "Motion":
        """The motion restricted to ``frames`` (a slice or index array)."""
        values = self.values[frames]
        return Motion(values.reshape(-1, self.values.shape[1]), self.channels, self.frame_rate, self.path)


# ----------------------------------------------------------------------------------------------
# Rotations


def _elementary(axis: str, radians: np.ndarray) -> np.ndarray:
    """(F, 3, 3) rotations by ``radians`` (F,) about the x, y or z axis."""
    c, s = np.cos(radians), np.sin(radians)
    one, zero = np.ones_like(c), np.zeros_like(c)
    rows = {
        "x": ((one, zero, zero), (zero, c, -s), (zero, s, c)),
        "y": ((c, zero, s), (zero, one, zero), (-s, zero, c)),
        "z": ((c, -s, zero), (s, c, zero), (zero, zero, one)),
    }[axis]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def _applied_in_order(axes: str, degrees: np.ndarray) -> np.ndarray:
    """(F, 3, 3) = R_last ... R_2 R_1: the elementary rotations of ``axes`` applied first to last.

    ``degrees`` is (F, len(axes)).
    """
    rot = np.broadcast_to(np.eye(3), (degrees.shape[0], 3, 3))
    for k, axis in enumerate(axes):
        rot = _elementary(axis, np.deg2rad(degrees[:, k])) @ rot
    return rot


def _axis_matrix(angles_deg, order: str) -> np.ndarray:
    """C of an ASF ``axis`` (values given as x y z, applied in ``order``)."""
    angles = dict(zip("XYZ", angles_deg))
    return _applied_in_order(order.lower(), np.array([[angles[a] for a in order]]))[0]


def _topological_order(bones) -> list[int]:
    index = {b.name: i for i, b in enumerate(bones)}
    order, frontier = [], ["root"]
    while frontier:
        parent = frontier.pop(0)
        children = [index[b.name] for b in bones if b.parent == parent]
        order += children
        frontier += [bones[c].name for c in children]
    if len(order) != len(bones):
        missing = sorted(set(range(len(bones))) - set(order))
        raise InputError(f"AsfSkeleton: bones {[bones[i].name for i in missing]} are not connected to the root (a cycle?)")
    return order


# ----------------------------------------------------------------------------------------------
# File reading helpers


def _read_lines(path: str | Path) -> list[str]:
    """Lines of a text file without their line endings (CRLF, LF or CR)."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise ParseError(path, f"cannot read file ({exc.strerror or exc})") from None
    text = data.decode("utf-8", errors="replace")
    return text.replace("\r\n", "\n").replace("\r", "\n").split("\n")


def _floats(path, tokens, count, what, line) -> tuple[float, ...]:
    if len(tokens) < count:
        raise ParseError(path, f"{what}: expected {count} numbers, got {len(tokens)} ({' '.join(tokens)!r})", line)
    try:
        values = tuple(float(t) for t in tokens[:count])
    except ValueError:
        raise ParseError(path, f"{what}: expected {count} numbers, got {' '.join(tokens[:count])!r}", line) from None
    if not all(math.isfinite(v) for v in values):
        raise ParseError(path, f"{what}: expected finite numbers, got {' '.join(tokens[:count])!r}", line)
    return values


# ----------------------------------------------------------------------------------------------
# ASF


def read_asf(path: str | Path) -> AsfSkeleton:
    """Read an Acclaim skeleton file (``.asf``); bone lengths and the root position come out in metres.

    Accepts CRLF and LF files, ``#`` comments, ``:units`` (``length``, ``angle deg|rad``; defaults
    1.0 and deg) and ignores sections and bone keys it does not use (``:documentation``,
    ``bodymass``, ...). Raises :class:`~jaxskel.errors.ParseError` naming the file, the line and the
    problem for malformed content.
    """
    lines = _read_lines(path)
    # The file's stem names the subject ("13" for 13.asf): CMU's ':name' is 'VICON' in every file.
    name = Path(path).stem
    length_unit, angle_unit = 1.0, "deg"
    root: dict = {}
    raw_bones: list[dict] = []
    bone: dict | None = None
    last_key = None
    parents: dict[str, tuple[str, int]] = {}
    hierarchy_lines: list[tuple[list[str], int]] = []
    in_hierarchy_block = False
    seen_sections: set[str] = set()
    section = None

    for lineno, raw in enumerate(lines, 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        tokens = line.split()
        if tokens[0].startswith(":"):
            if bone is not None:
                raise ParseError(path, f"bone block opened at line {bone['line']} has no 'end' before {tokens[0]}", lineno)
            section = tokens[0][1:].lower()
            seen_sections.add(section)
            continue
        key = tokens[0].lower()
        if section == "units":
            if key == "length":
                (length_unit,) = _floats(path, tokens[1:], 1, "units length", lineno)
                if length_unit <= 0:
                    raise ParseError(path, f"units length: expected a positive number, got {tokens[1]}", lineno)
            elif key == "angle":
                if len(tokens) < 2 or tokens[1].lower() not in ("deg", "rad"):
                    raise ParseError(path, f"units angle: expected 'deg' or 'rad', got {' '.join(tokens[1:])!r}", lineno)
                angle_unit = tokens[1].lower()
        elif section == "root":
            if key == "order":
                order = tuple(t.lower() for t in tokens[1:])
                bad = [t for t in order if t not in ROTATION_DOFS + TRANSLATION_DOFS]
                if bad or len(set(order)) != len(order):
                    raise ParseError(path, f"root order: expected distinct channels among TX TY TZ RX RY RZ, got {' '.join(tokens[1:])!r}", lineno)
                root["order"] = order
            elif key == "axis":
                if len(tokens) != 2 or tokens[1].upper() not in _AXIS_ORDERS:
                    raise ParseError(path, f"root axis: expected an order like XYZ, got {' '.join(tokens[1:])!r}", lineno)
                root["axis"] = tokens[1].upper()
            elif key == "position":
                root["position"] = _floats(path, tokens[1:], 3, "root position", lineno)
            elif key == "orientation":
                root["orientation"] = _floats(path, tokens[1:], 3, "root orientation", lineno)
        elif section == "bonedata":
            if key == "begin":
                if bone is not None:
                    raise ParseError(path, f"'begin' inside the bone block opened at line {bone['line']} (missing 'end')", lineno)
                bone, last_key = {"line": lineno, "limits": []}, None
                continue
            if bone is None:
                raise ParseError(path, f"expected 'begin' of a bone block, got {line!r}", lineno)
            if key == "end":
                raw_bones.append(_finish_bone(path, bone, lineno))
                bone = None
                continue
            if key == "limits" or (last_key == "limits" and tokens[0].startswith("(")):
                text = line[len("limits"):] if key == "limits" else line
                pairs = re.findall(rf"\(\s*({_FLOAT})\s*,?\s*({_FLOAT})\s*\)", text)
                if not pairs or re.sub(rf"\(\s*({_FLOAT})\s*,?\s*({_FLOAT})\s*\)", "", text).strip():
                    raise ParseError(path, f"limits: expected '(min max)' pairs, got {text.strip()!r}", lineno)
                bone["limits"] += [(float(a), float(b)) for a, b in pairs]
                last_key = "limits"
                continue
            last_key = key
            if key == "name":
                if len(tokens) != 2:
                    raise ParseError(path, f"bone name: expected one name, got {' '.join(tokens[1:])!r}", lineno)
                earlier = next((b["line"] for b in raw_bones if b["name"] == tokens[1]), None)
                if earlier is not None or tokens[1] == "root":
                    where = "the root's name" if earlier is None else f"the bone block opened at line {earlier}"
                    raise ParseError(path, f"bone name: expected a unique name, got {tokens[1]!r}, already {where}", lineno)
                bone["name"] = tokens[1]
            elif key == "direction":
                bone["direction"] = (_floats(path, tokens[1:], 3, "bone direction", lineno), lineno)
            elif key == "length":
                bone["length"] = (_floats(path, tokens[1:], 1, "bone length", lineno)[0], lineno)
            elif key == "axis":
                values = _floats(path, tokens[1:], 3, "bone axis", lineno)
                order = tokens[4].upper() if len(tokens) > 4 else ""
                if order not in _AXIS_ORDERS:
                    raise ParseError(path, f"bone axis: expected three angles and an order like XYZ, got {' '.join(tokens[1:])!r}", lineno)
                bone["axis"] = (values, order)
            elif key == "dof":
                dof = tuple(t.lower() for t in tokens[1:])
                bad = [t for t in dof if t not in ROTATION_DOFS]
                if bad or len(set(dof)) != len(dof):
                    raise ParseError(path, f"bone dof: expected distinct rotations among rx ry rz (translation and length dofs are not supported), got {' '.join(tokens[1:])!r}", lineno)
                bone["dof"] = (dof, lineno)
        elif section == "hierarchy":
            if key == "begin":
                in_hierarchy_block = True
            elif key == "end":
                in_hierarchy_block = False
            elif not in_hierarchy_block:
                raise ParseError(path, f"hierarchy: expected 'begin', got {line!r}", lineno)
            else:
                hierarchy_lines.append((tokens, lineno))
        # other sections (version, documentation, unknown ones) are ignored
    if bone is not None:
        raise ParseError(path, f"bone block opened at line {bone['line']} has no 'end'", len(lines))
    for required in ("root", "bonedata"):
        if required not in seen_sections:
            raise ParseError(path, f"missing section ':{required}'")
    if "order" not in root:
        raise ParseError(path, "root: missing 'order'")
    if not raw_bones:
        raise ParseError(path, "expected bone blocks ('begin' ... 'end') in :bonedata, got none (truncated file?)", len(lines))

    names = [b["name"] for b in raw_bones]
    for tokens, lineno in hierarchy_lines:
        parent = tokens[0]
        if parent != "root" and parent not in names:
            raise ParseError(path, f"hierarchy: parent '{parent}' is not a bone of :bonedata", lineno)
        if len(tokens) < 2:
            raise ParseError(path, f"hierarchy: expected a parent and its children, got {' '.join(tokens)!r}", lineno)
        for child in tokens[1:]:
            if child not in names:
                raise ParseError(path, f"hierarchy: child '{child}' is not a bone of :bonedata", lineno)
            if child in parents:
                raise ParseError(path, f"hierarchy: bone '{child}' already has parent '{parents[child][0]}' (line {parents[child][1]})", lineno)
            parents[child] = (parent, lineno)

    scale = METRES_PER_INCH / length_unit
    to_deg = 1.0 if angle_unit == "deg" else 180.0 / math.pi
    bones = []
    for b in raw_bones:
        if b["name"] not in parents:
            raise ParseError(path, f"bone '{b['name']}' has no parent in :hierarchy", b["line"])
        bones.append(AsfBone(
            name=b["name"],
            direction=b["direction"],
            length=b["length"] * scale,
            axis=tuple(a * to_deg for a in b["axis"][0]),
            axis_order=b["axis"][1],
            dof=b["dof"],
            parent=parents[b["name"]][0],
            limits=tuple((lo * to_deg, hi * to_deg) for lo, hi in b["limits"]),
        ))
    position = root.get("position", (0.0, 0.0, 0.0))
    try:
        return AsfSkeleton(
            name=name,
            bones=tuple(bones),
            root_order=root["order"],
            root_axis=root.get("axis", "XYZ"),
            root_position=tuple(p * scale for p in position),
            root_orientation=tuple(o * to_deg for o in root.get("orientation", (0.0, 0.0, 0.0))),
            length_scale=scale,
            path=str(path),
        )
    except InputError as exc:
        raise ParseError(path, str(exc)) from None


def _finish_bone(path, bone: dict, lineno: int) -> dict:
    where = f"bone block opened at line {bone['line']}"
    if "name" not in bone:
        raise ParseError(path, f"{where} has no 'name'", lineno)
    where = f"bone '{bone['name']}'"
    for key in ("direction", "length"):
        if key not in bone:
            raise ParseError(path, f"{where} has no '{key}'", lineno)
    direction, dline = bone["direction"]
    norm = math.sqrt(sum(d * d for d in direction))
    length, lline = bone["length"]
    if length < 0:
        raise ParseError(path, f"{where}: expected a length >= 0, got {length}", lline)
    if norm < 1e-9:
        if length > 0:
            raise ParseError(path, f"{where}: direction is the zero vector", dline)
        direction, norm = (0.0, 1.0, 0.0), 1.0
    dof, dofline = bone.get("dof", ((), lineno))
    if bone["limits"] and len(bone["limits"]) != len(dof):
        raise ParseError(path, f"{where}: {len(bone['limits'])} limits for {len(dof)} dofs", dofline)
    return {
        "name": bone["name"],
        "line": bone["line"],
        "direction": tuple(d / norm for d in direction),
        "length": length,
        "axis": bone.get("axis", ((0.0, 0.0, 0.0), "XYZ")),
        "dof": dof,
        "limits": bone["limits"],
    }


# ----------------------------------------------------------------------------------------------
# AMC


def read_amc(path: str | Path, skeleton: AsfSkeleton, frame_rate: float | int = CMU_FRAME_RATE) -> Motion:
    """Read an Acclaim motion file (``.amc``) for ``skeleton``; ``frame_rate`` in frames/s (CMU: 120).

    Requires a ``:DEGREES`` or ``:RADIANS`` header, consecutive frame numbers, and in every frame
    exactly one line per bone with dofs (the root included) with as many values as the bone has
    dofs, in any order. Bones without dofs may be listed with no values. Angles come out in degrees,
    root translations in metres. Any violation raises :class:`~jaxskel.errors.ParseError` naming the
    file, the line and the problem.
    """
    lines = _read_lines(path)
    angle_unit, start = None, len(lines)
    for k, raw in enumerate(lines):
        s = raw.strip()
        if not s or s.startswith("#"):
            continue
        if s.startswith(":"):
            keyword = s.split()[0].upper()
            if keyword == ":DEGREES":
                angle_unit = "deg"
            elif keyword == ":RADIANS":
                angle_unit = "rad"
            continue
        start = k
        break
    if angle_unit is None:
        raise ParseError(path, "missing ':DEGREES' (or ':RADIANS') header before the first frame", start + 1 if start < len(lines) else None)

    body = [s.strip() for s in lines[start:]]
    kept = [k for k, s in enumerate(body) if s]
    if not kept:
        raise ParseError(path, "no frames after the header", start + 1)
    text = [body[k] for k in kept]
    lineno = np.asarray(kept, dtype=np.int64) + start + 1
    # ASCII digits only: str.isdigit() also accepts characters such as '²' that int() refuses.
    is_frame = np.fromiter((s.isascii() and s.isdigit() for s in text), dtype=bool, count=len(text))
    if not is_frame[0]:
        raise ParseError(path, f"expected a frame number, got {text[0][:60]!r}", int(lineno[0]))

    frame_rows = np.flatnonzero(is_frame)
    too_long = [k for k in frame_rows if len(text[k].lstrip("0")) > MAX_FRAME_DIGITS]
    if too_long:
        k = too_long[0]
        raise ParseError(path, f"frame number: expected at most {MAX_FRAME_DIGITS} digits, got {text[k][:60]!r}", int(lineno[k]))
    numbers = np.array([int(text[k]) for k in frame_rows], dtype=np.int64)
    expected = numbers[0] + np.arange(len(numbers))
    bad = np.flatnonzero(numbers != expected)
    if bad.size:
        k = bad[0]
        raise ParseError(path, f"frame number {numbers[k]} follows frame {numbers[k - 1]} (expected {numbers[k - 1] + 1})", int(lineno[frame_rows[k]]))
    n_frames = len(numbers)

    bone_rows = np.flatnonzero(~is_frame)
    split = [text[k].split() for k in bone_rows]
    names = [p[0] for p in split]
    counts = np.fromiter((len(p) - 1 for p in split), dtype=np.int64, count=len(split))
    point_names = skeleton.point_names  # index 0 is the root
    index = {n: i for i, n in enumerate(point_names)}
    bone_of = np.fromiter((index.get(n, -1) for n in names), dtype=np.int64, count=len(names))
    unknown = np.flatnonzero(bone_of < 0)
    if unknown.size:
        k = unknown[0]
        raise ParseError(path, f"bone '{names[k]}' is not in the skeleton {skeleton.path or skeleton.name}", int(lineno[bone_rows[k]]))
    ndof = np.array([len(skeleton.root_order)] + [len(b.dof) for b in skeleton.bones], dtype=np.int64)
    wrong = np.flatnonzero(counts != ndof[bone_of])
    if wrong.size:
        k = wrong[0]
        dofs = skeleton.root_order if bone_of[k] == 0 else skeleton.bones[bone_of[k] - 1].dof
        raise ParseError(path, f"bone '{names[k]}': expected {ndof[bone_of[k]]} values ({' '.join(dofs) or 'no dofs'}), got {counts[k]}", int(lineno[bone_rows[k]]))

    frame_of = np.cumsum(is_frame)[bone_rows] - 1
    n_points = len(point_names)
    slot = frame_of * n_points + bone_of
    order = np.argsort(slot, kind="stable")
    dup = np.flatnonzero(np.diff(slot[order]) == 0)
    if dup.size:
        k = order[dup[0] + 1]
        raise ParseError(path, f"bone '{names[k]}' appears twice in frame {numbers[frame_of[k]]}", int(lineno[bone_rows[k]]))
    present = np.zeros((n_frames, n_points), dtype=bool)
    present[frame_of, bone_of] = True
    missing = ~present & (ndof > 0)[None, :]
    if missing.any():
        f = int(np.flatnonzero(missing.any(axis=1))[0])
        absent = [point_names[i] for i in np.flatnonzero(missing[f])]
        what = "truncated file? " if f == n_frames - 1 else ""
        raise ParseError(path, f"{what}frame {numbers[f]} lacks bone(s) {', '.join(absent)}", int(lineno[frame_rows[f]]))

    tokens = list(itertools.chain.from_iterable(p[1:] for p in split))
    try:
        flat = np.array(tokens, dtype=np.float64)
    except ValueError:
        flat = None
    if flat is None or not np.all(np.isfinite(flat)):
        for k, p in enumerate(split):
            try:
                if not all(math.isfinite(float(t)) for t in p[1:]):
                    raise ValueError
            except ValueError:
                raise ParseError(path, f"bone '{p[0]}': expected finite numbers, got {' '.join(p[1:])!r}", int(lineno[bone_rows[k]])) from None

    # Scatter each line's values into its frame's row at its bone's first column.
    first_col = np.concatenate([[0], np.cumsum(ndof)[:-1]])
    n_cols = int(ndof.sum())
    starts = frame_of * n_cols + first_col[bone_of]
    within = np.arange(len(flat)) - np.repeat(np.cumsum(counts) - counts, counts)
    values = np.empty(n_frames * n_cols)
    values[np.repeat(starts, counts) + within] = flat
    values = values.reshape(n_frames, n_cols)

    channels = skeleton.channels
    is_translation = np.array([d in TRANSLATION_DOFS for _, d in channels])
    if angle_unit == "rad":
        values[:, ~is_translation] = np.rad2deg(values[:, ~is_translation])
    values[:, is_translation] *= skeleton.length_scale
    return Motion(values, channels, float(frame_rate), str(path))


def write_amc(path: str | Path, skeleton: AsfSkeleton, motion: Motion) -> None:
    """Write ``motion`` as an AMC file (``:DEGREES``, ASF length units, frames numbered from 1)."""
    _check_channels(skeleton, motion)
    values = np.array(motion.values)
    is_translation = np.array([d in TRANSLATION_DOFS for _, d in motion.channels], dtype=bool)
    values[:, is_translation] /= skeleton.length_scale
    groups = [(n, motion.columns(n)) for n in skeleton.point_names]
    groups = [(n, cols) for n, cols in groups if cols]
    out = ["# written by jaxskel", ":FULLY-SPECIFIED", ":DEGREES"]
    for f in range(motion.n_frames):
        out.append(str(f + 1))
        row = values[f]
        out += [name + " " + " ".join(repr(float(v)) for v in row[cols]) for name, cols in groups]
    Path(path).write_text("\n".join(out) + "\n")


def load_cmu_trial(cmu_dir: str | Path, trial: str) -> tuple[AsfSkeleton, Motion]:
    """Skeleton and motion of a CMU trial such as ``"13_29"``: ``<cmu_dir>/13/13.asf`` and ``13_29.amc``."""
    match = re.fullmatch(r"(\d+)_(\d+)", str(trial))
    if not match:
        raise InputError(f"trial: expected a CMU trial name like '13_29', got {trial!r}")
    subject = match.group(1)
    folder = Path(cmu_dir) / subject
    asf, amc = folder / f"{subject}.asf", folder / f"{trial}.amc"
    for file in (asf, amc):
        if not file.is_file():
            raise InputError(f"trial {trial!r}: expected the file {file} (layout <cmu_dir>/<subject>/<subject>.asf, <trial>.amc); not found")
    skeleton = read_asf(asf)
    return skeleton, read_amc(amc, skeleton)


def zero_motion(skeleton: AsfSkeleton, n_frames: int = 1, frame_rate: float | int = CMU_FRAME_RATE) -> Motion:
    """The skeleton's zero pose (all angles 0, root at the ASF ``position``) for ``n_frames`` frames."""
    values = np.zeros((n_frames, len(skeleton.channels)))
    for k, d in enumerate(skeleton.root_order):
        if d in TRANSLATION_DOFS:
            values[:, k] = skeleton.root_position[TRANSLATION_DOFS.index(d)]
    return Motion(values, skeleton.channels, frame_rate)


# ----------------------------------------------------------------------------------------------
# Forward kinematics


def _check_channels(skeleton: AsfSkeleton, motion: Motion) -> None:
    if motion.channels != skeleton.channels:
        raise InputError(
            f"motion: expected the channels of skeleton '{skeleton.name}' ({len(skeleton.channels)} columns), "
            f"got {len(motion.channels)} different ones (motion {motion.path or ''} read for another skeleton?)"
        )


def _asf_fk(skeleton: AsfSkeleton, motion: Motion) -> tuple[np.ndarray, np.ndarray]:
    """Tips (F, P, 3) and global rotations (F, P, 3, 3) in the ASF's y-up frame, metres."""
    _check_channels(skeleton, motion)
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
    c_root = _axis_matrix(skeleton.root_orientation, skeleton.root_axis)
    root_rot = c_root @ _applied_in_order(rot_axes, values[:, rot_cols]) @ c_root.T

    n_points = len(skeleton.bones) + 1
    tips = np.empty((n_frames, n_points, 3))
    rots = np.empty((n_frames, n_points, 3, 3))
    tips[:, 0], rots[:, 0] = translation, root_rot
    slot = {"root": 0} | {b.name: i + 1 for i, b in enumerate(skeleton.bones)}
    for i in _topological_order(skeleton.bones):
        bone = skeleton.bones[i]
        parent = slot[bone.parent]
        if bone.dof:
            c = _axis_matrix(bone.axis, bone.axis_order)
            local = c @ _applied_in_order("".join(d[1] for d in bone.dof), values[:, cols[bone.name]]) @ c.T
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
    tips, _ = _asf_fk(skeleton, motion)
    return tips @ Y_UP_TO_Z_UP.T, skeleton.point_names


def rest_positions(skeleton: AsfSkeleton) -> tuple[Float[np.ndarray, "P 3"], tuple[str, ...]]:
    """Positions (P, 3) of the zero pose (z up, metres) and their names."""
    positions, names = forward_kinematics(skeleton, zero_motion(skeleton))
    return positions[0], names


# ----------------------------------------------------------------------------------------------
# BVH

_BVH_CHANNELS = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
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
            raise InputError(f"BvhMotion.parents: expected -1 for joint 0 and each parent before its child, got {self.parents}")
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


def read_bvh(path: str | Path) -> BvhMotion:
    """Read a BVH file (one ROOT; channel names case-insensitive). Raises ParseError on bad content."""
    lines = _read_lines(path)
    tokens = [(tok, n) for n, raw in enumerate(lines, 1) for tok in raw.split()]
    pos = 0

    def take(expected: str | None = None) -> tuple[str, int]:
        nonlocal pos
        if pos >= len(tokens):
            raise ParseError(path, f"unexpected end of file{'' if expected is None else f', expected {expected!r}'}", len(lines))
        tok, n = tokens[pos]
        if expected is not None and tok.upper() != expected.upper():
            raise ParseError(path, f"expected {expected!r}, got {tok!r}", n)
        pos += 1
        return tok, n

    names, parents, offsets, channels, end_site = [], [], [], [], []
    joint_lines: dict[str, int] = {}

    def joint(parent: int, is_end: bool, name: str, line: int, depth: int = 0) -> None:
        if depth > MAX_BVH_DEPTH:
            raise ParseError(path, f"joint {name!r}: expected a hierarchy at most {MAX_BVH_DEPTH} joints deep, got deeper", line)
        if not is_end:
            if name in joint_lines:
                raise ParseError(path, f"joint name {name!r}: expected unique joint names, got it again (first at line {joint_lines[name]})", line)
            joint_lines[name] = line
        index = len(names)
        names.append(name)
        parents.append(parent)
        end_site.append(is_end)
        take("{")
        take("OFFSET")
        values = [take() for _ in range(3)]
        offsets.append(_floats(path, [v for v, _ in values], 3, "OFFSET", values[0][1]))
        chans: tuple[str, ...] = ()
        if not is_end:
            if pos < len(tokens) and tokens[pos][0].upper() == "CHANNELS":
                _, n = take()
                count, n = take()
                if not (count.isascii() and count.isdigit()):
                    raise ParseError(path, f"CHANNELS: expected a count, got {count!r}", n)
                found = []
                for _ in range(int(count)):
                    tok, n = take()
                    canon = {c.upper(): c for c in _BVH_CHANNELS}.get(tok.upper())
                    if canon is None:
                        raise ParseError(path, f"CHANNELS: expected names among {_BVH_CHANNELS}, got {tok!r}", n)
                    found.append(canon)
                chans = tuple(found)
        channels.append(chans)
        while True:
            tok, n = take()
            key = tok.upper()
            if key == "}":
                return
            if is_end:
                raise ParseError(path, f"End Site: expected '}}', got {tok!r}", n)
            if key == "JOINT":
                child, child_line = take()
                joint(index, False, child, child_line, depth + 1)
            elif key == "END":
                take("Site")
                joint(index, True, f"{names[index]}_end", n, depth + 1)
            else:
                raise ParseError(path, f"expected JOINT, End Site or '}}', got {tok!r}", n)

    take("HIERARCHY")
    take("ROOT")
    root_name, root_line = take()
    joint(-1, False, root_name, root_line)
    tok, n = take("MOTION")
    take("Frames:")
    count, n = take()
    if not (count.isascii() and count.isdigit()):
        raise ParseError(path, f"Frames: expected a frame count, got {count!r}", n)
    n_frames = int(count)
    take("Frame")
    _, time_line = take("Time:")
    (frame_time,) = _floats(path, [take()[0]], 1, "Frame Time", time_line)
    if frame_time <= 0:
        raise ParseError(path, f"Frame Time: expected > 0 s, got {frame_time}", time_line)

    width = sum(len(c) for c in channels)
    first = tokens[pos][1] if pos < len(tokens) else len(lines) + 1
    rows = [(n, raw.split()) for n, raw in enumerate(lines[first - 1:], first) if raw.strip()]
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
    return BvhMotion(tuple(names), tuple(parents), np.array(offsets), tuple(channels), values, frame_time, tuple(end_site), str(path))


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


def bvh_forward_kinematics(
    bvh: BvhMotion, *, length_scale: float | int, up: str = "y"
) -> tuple[Float[np.ndarray, "F P 3"], tuple[str, ...]]:
    """World positions (F, P, 3) of every BVH joint and End Site, metres, z up, and their names.

    ``length_scale``: metres per BVH length unit (0.01 for centimetres, 0.0254 for inches,
    :data:`CMU_LENGTH_SCALE` for BVH conversions that keep CMU's ASF units). ``up``: the file's up
    axis, ``"y"`` (the BVH custom and CMU conversions; converted by (x, y, z) -> (x, -z, y)) or
    ``"z"`` (kept). Each joint's rotation channels are composed in their listed order
    (``Zrotation Xrotation Yrotation``: ``R = Rz Rx Ry``); position channels are added to the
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
        vals = bvh.values[:, column:column + len(chans)]
        column += len(chans)
        local_t = np.broadcast_to(bvh.offsets[j], (n_frames, 3)).copy()
        rot = np.broadcast_to(np.eye(3), (n_frames, 3, 3))
        for k, c in enumerate(chans):
            axis = "xyz".index(c[0].lower())
            if c.endswith("position"):
                local_t[:, axis] += vals[:, k]
            else:
                rot = rot @ _elementary(c[0].lower(), np.deg2rad(vals[:, k]))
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

    if rotation_order.upper() not in _AXIS_ORDERS:
        raise InputError(f"rotation_order: expected a permutation of XYZ, got {rotation_order!r}")
    if not length_scale > 0:
        raise InputError(f"length_scale: expected metres per BVH unit > 0, got {length_scale}")
    order = rotation_order.upper()
    rot_channels = tuple(f"{a}rotation" for a in order)
    tips, rots = _asf_fk(skeleton, motion)
    slot = {"root": 0} | {b.name: i + 1 for i, b in enumerate(skeleton.bones)}

    def euler(local: np.ndarray) -> np.ndarray:  # intrinsic, listed order = matrix product order
        return Rotation.from_matrix(local).as_euler(order, degrees=True)

    names, parents, offsets, channels, end_site, columns = ["root"], [-1], [np.zeros(3)], [("Xposition", "Yposition", "Zposition") + rot_channels], [False], []
    columns.append(np.concatenate([tips[:, 0] / length_scale, euler(rots[:, 0])], axis=1))

    def emit(bone: AsfBone, parent_joint: int) -> None:
        me = len(names)
        names.append(bone.name)
        parents.append(parent_joint)
        end_site.append(False)
        parent_bone = None if bone.parent == "root" else skeleton.bone(bone.parent)
        offsets.append(np.zeros(3) if parent_bone is None else parent_bone.length * np.asarray(parent_bone.direction) / length_scale)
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
    return BvhMotion(tuple(names), tuple(parents), np.array(offsets), tuple(channels),
                     np.concatenate(columns, axis=1), 1.0 / motion.frame_rate, tuple(end_site))
