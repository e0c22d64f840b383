"""Acclaim skeleton files (``.asf``, CMU): the bone tree in metres and degrees.

Conventions (those of CMU's own viewer and of the common ASF/AMC parsers):

- ``:units length L`` means one ASF length unit is ``1/L`` inches, i.e. ``0.0254 / L`` metres (CMU:
  ``L = 0.45``, one unit ~ 5.644 cm). Bone lengths and root translations are in these units.
  ``angle deg|rad`` applies to ``axis``, ``orientation`` and ``limits`` of the ASF.
- A bone's ``direction`` (a unit vector) and ``length`` are given in the global frame of the
  zero pose. Its ``axis a_x a_y a_z ORDER`` gives the rotation ``C`` of the bone's local frame, the
  elementary rotations applied in ``ORDER`` (``XYZ``: about x first, so ``C = Rz Ry Rx``).
- Root: ``order`` lists the root's AMC channels (CMU: ``TX TY TZ RX RY RZ``); ``axis`` is the
  order of the ``orientation`` rotations.

How the AMC angles move the bones is in :mod:`jaxskel.mocap.fk`.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import re
from collections.abc import Callable
from pathlib import Path
from typing import cast

from jaxskel.errors import InputError, ParseError
from jaxskel.mocap._text import FLOAT, floats, read_lines

METRES_PER_INCH = 0.0254
# CMU's ASF length unit (``:units length 0.45``) in metres: (1/0.45) inch.
CMU_LENGTH_SCALE = METRES_PER_INCH / 0.45

ROTATION_DOFS = ("rx", "ry", "rz")
TRANSLATION_DOFS = ("tx", "ty", "tz")
AXIS_ORDERS = frozenset("".join(p) for p in itertools.permutations("XYZ"))
_LIMIT_PAIR = rf"\(\s*({FLOAT})\s*,?\s*({FLOAT})\s*\)"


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
        topological_order(self.bones)  # raises on cycles

    @property
    def bone_names(self) -> tuple[str, ...]:
        return tuple(b.name for b in self.bones)

    @property
    def point_names(self) -> tuple[str, ...]:
        """Names of the points :func:`~jaxskel.mocap.forward_kinematics` returns: ``"root"``, then each bone's tip."""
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


def topological_order(bones) -> list[int]:
    """Indices of ``bones`` parents first (breadth first from the root); a cycle raises InputError."""
    index = {b.name: i for i, b in enumerate(bones)}
    order, frontier = [], ["root"]
    while frontier:
        parent = frontier.pop(0)
        children = [index[b.name] for b in bones if b.parent == parent]
        order += children
        frontier += [bones[c].name for c in children]
    if len(order) != len(bones):
        missing = sorted(set(range(len(bones))) - set(order))
        raise InputError(
            f"AsfSkeleton: bones {[bones[i].name for i in missing]} are not connected to the root (a cycle?)"
        )
    return order


# ----------------------------------------------------------------------------------------------
# Reading


def read_asf(path: str | Path) -> AsfSkeleton:
    """Read an Acclaim skeleton file (``.asf``); bone lengths and the root position come out in metres.

    Accepts CRLF and LF files, ``#`` comments, ``:units`` (``length``, ``angle deg|rad``; defaults
    1.0 and deg) and ignores sections and bone keys it does not use (``:documentation``,
    ``bodymass``, ...). Raises :class:`~jaxskel.errors.ParseError` naming the file, the line and the
    problem for malformed content.
    """
    lines = read_lines(path)
    parse = _AsfParse(path)
    for lineno, raw in enumerate(lines, 1):
        parse.line(raw, lineno)
    parse.check_complete(len(lines))
    parents = _asf_parents(path, parse.raw_bones, parse.hierarchy_lines)
    return _asf_skeleton(parse, parents)


@dataclasses.dataclass
class _AsfParse:
    """What :func:`read_asf` has read so far, line by line, section by section."""

    path: str | Path
    length_unit: float = 1.0
    angle_unit: str = "deg"
    root: dict = dataclasses.field(default_factory=dict)
    raw_bones: list[dict] = dataclasses.field(default_factory=list)
    bone: dict | None = None  # the open bone block
    last_key: str | None = None  # the bone key before, for limits continued on the next lines
    hierarchy_lines: list[tuple[list[str], int]] = dataclasses.field(default_factory=list)
    in_hierarchy_block: bool = False
    seen_sections: set[str] = dataclasses.field(default_factory=set)
    section: str | None = None

    def line(self, raw: str, lineno: int) -> None:
        line = raw.split("#", 1)[0].strip()
        if not line:
            return
        tokens = line.split()
        if tokens[0].startswith(":"):
            if self.bone is not None:
                raise ParseError(
                    self.path, f"bone block opened at line {self.bone['line']} has no 'end' before {tokens[0]}", lineno
                )
            self.section = tokens[0][1:].lower()
            self.seen_sections.add(self.section)
            return
        handlers: dict[str | None, Callable[[str, list[str], str, int], None]] = {
            "units": self.units_line,
            "root": self.root_line,
            "bonedata": self.bonedata_line,
            "hierarchy": self.hierarchy_line,
        }
        handler = handlers.get(self.section)
        if handler is not None:  # other sections (version, documentation, unknown ones) are ignored
            handler(tokens[0].lower(), tokens, line, lineno)

    def units_line(self, key: str, tokens: list[str], line: str, lineno: int) -> None:
        path = self.path
        if key == "length":
            (self.length_unit,) = floats(path, tokens[1:], 1, "units length", lineno)
            if self.length_unit <= 0:
                raise ParseError(path, f"units length: expected a positive number, got {tokens[1]}", lineno)
        elif key == "angle":
            if len(tokens) < 2 or tokens[1].lower() not in ("deg", "rad"):
                raise ParseError(path, f"units angle: expected 'deg' or 'rad', got {' '.join(tokens[1:])!r}", lineno)
            self.angle_unit = tokens[1].lower()

    def root_line(self, key: str, tokens: list[str], line: str, lineno: int) -> None:
        path, given = self.path, " ".join(tokens[1:])
        if key == "order":
            order = tuple(t.lower() for t in tokens[1:])
            bad = [t for t in order if t not in ROTATION_DOFS + TRANSLATION_DOFS]
            if bad or len(set(order)) != len(order):
                raise ParseError(
                    path, f"root order: expected distinct channels among TX TY TZ RX RY RZ, got {given!r}", lineno
                )
            self.root["order"] = order
        elif key == "axis":
            if len(tokens) != 2 or tokens[1].upper() not in AXIS_ORDERS:
                raise ParseError(path, f"root axis: expected an order like XYZ, got {given!r}", lineno)
            self.root["axis"] = tokens[1].upper()
        elif key == "position":
            self.root["position"] = floats(path, tokens[1:], 3, "root position", lineno)
        elif key == "orientation":
            self.root["orientation"] = floats(path, tokens[1:], 3, "root orientation", lineno)

    def bonedata_line(self, key: str, tokens: list[str], line: str, lineno: int) -> None:
        path = self.path
        if key == "begin":
            if self.bone is not None:
                raise ParseError(
                    path, f"'begin' inside the bone block opened at line {self.bone['line']} (missing 'end')", lineno
                )
            self.bone, self.last_key = {"line": lineno, "limits": []}, None
        elif self.bone is None:
            raise ParseError(path, f"expected 'begin' of a bone block, got {line!r}", lineno)
        elif key == "end":
            self.raw_bones.append(_finish_bone(path, self.bone, lineno))
            self.bone = None
        elif key == "limits" or (self.last_key == "limits" and tokens[0].startswith("(")):
            self.bone["limits"] += _limits(path, line[len("limits") :] if key == "limits" else line, lineno)
            self.last_key = "limits"
        else:
            self.last_key = key
            self.bone_key(key, tokens, lineno)

    def bone_key(self, key: str, tokens: list[str], lineno: int) -> None:
        # Called inside a bone block only: self.bone is open.
        path, bone, given = self.path, cast(dict, self.bone), " ".join(tokens[1:])
        if key == "name":
            if len(tokens) != 2:
                raise ParseError(path, f"bone name: expected one name, got {given!r}", lineno)
            earlier = next((b["line"] for b in self.raw_bones if b["name"] == tokens[1]), None)
            if earlier is not None or tokens[1] == "root":
                where = "the root's name" if earlier is None else f"the bone block opened at line {earlier}"
                raise ParseError(path, f"bone name: expected a unique name, got {tokens[1]!r}, already {where}", lineno)
            bone["name"] = tokens[1]
        elif key == "direction":
            bone["direction"] = (floats(path, tokens[1:], 3, "bone direction", lineno), lineno)
        elif key == "length":
            bone["length"] = (floats(path, tokens[1:], 1, "bone length", lineno)[0], lineno)
        elif key == "axis":
            values = floats(path, tokens[1:], 3, "bone axis", lineno)
            order = tokens[4].upper() if len(tokens) > 4 else ""
            if order not in AXIS_ORDERS:
                raise ParseError(path, f"bone axis: expected three angles and an order like XYZ, got {given!r}", lineno)
            bone["axis"] = (values, order)
        elif key == "dof":
            dof = tuple(t.lower() for t in tokens[1:])
            bad = [t for t in dof if t not in ROTATION_DOFS]
            if bad or len(set(dof)) != len(dof):
                raise ParseError(
                    path,
                    "bone dof: expected distinct rotations among rx ry rz (translation and length dofs "
                    f"are not supported), got {given!r}",
                    lineno,
                )
            bone["dof"] = (dof, lineno)

    def hierarchy_line(self, key: str, tokens: list[str], line: str, lineno: int) -> None:
        if key == "begin":
            self.in_hierarchy_block = True
        elif key == "end":
            self.in_hierarchy_block = False
        elif not self.in_hierarchy_block:
            raise ParseError(self.path, f"hierarchy: expected 'begin', got {line!r}", lineno)
        else:
            self.hierarchy_lines.append((tokens, lineno))

    def check_complete(self, n_lines: int) -> None:
        """The file read to its end: no open bone block, the required sections, some bones."""
        path = self.path
        if self.bone is not None:
            raise ParseError(path, f"bone block opened at line {self.bone['line']} has no 'end'", n_lines)
        for required in ("root", "bonedata"):
            if required not in self.seen_sections:
                raise ParseError(path, f"missing section ':{required}'")
        if "order" not in self.root:
            raise ParseError(path, "root: missing 'order'")
        if not self.raw_bones:
            raise ParseError(
                path, "expected bone blocks ('begin' ... 'end') in :bonedata, got none (truncated file?)", n_lines
            )


def _limits(path, text: str, lineno: int) -> list[tuple[float, float]]:
    """The ``(min max)`` pairs of a ``limits`` line (or of its continuation lines)."""
    pairs = re.findall(_LIMIT_PAIR, text)
    if not pairs or re.sub(_LIMIT_PAIR, "", text).strip():
        raise ParseError(path, f"limits: expected '(min max)' pairs, got {text.strip()!r}", lineno)
    return [(float(a), float(b)) for a, b in pairs]


def _finish_bone(path, bone: dict, lineno: int) -> dict:
    """A closed bone block checked for its required keys, its direction normalised."""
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


def _asf_parents(path, raw_bones: list[dict], hierarchy_lines) -> dict[str, tuple[str, int]]:
    """Each bone's (parent, line of the :hierarchy entry), checked against the bones of :bonedata."""
    names = [b["name"] for b in raw_bones]
    parents: dict[str, tuple[str, int]] = {}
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
                raise ParseError(
                    path,
                    f"hierarchy: bone '{child}' already has parent '{parents[child][0]}' (line {parents[child][1]})",
                    lineno,
                )
            parents[child] = (parent, lineno)
    return parents


def _asf_skeleton(parse: _AsfParse, parents: dict[str, tuple[str, int]]) -> AsfSkeleton:
    """The skeleton in metres and degrees from what was read."""
    path = parse.path
    scale = METRES_PER_INCH / parse.length_unit
    to_deg = 1.0 if parse.angle_unit == "deg" else 180.0 / math.pi
    bones = []
    for b in parse.raw_bones:
        if b["name"] not in parents:
            raise ParseError(path, f"bone '{b['name']}' has no parent in :hierarchy", b["line"])
        bones.append(
            AsfBone(
                name=b["name"],
                direction=b["direction"],
                length=b["length"] * scale,
                axis=tuple(a * to_deg for a in b["axis"][0]),
                axis_order=b["axis"][1],
                dof=b["dof"],
                parent=parents[b["name"]][0],
                limits=tuple((lo * to_deg, hi * to_deg) for lo, hi in b["limits"]),
            )
        )
    root = parse.root
    position = root.get("position", (0.0, 0.0, 0.0))
    try:
        return AsfSkeleton(
            # The file's stem names the subject ("13" for 13.asf): CMU's ':name' is 'VICON' in every file.
            name=Path(path).stem,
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
