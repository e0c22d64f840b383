"""Acclaim motion files (``.amc``, CMU): the joint angles of every frame, and CMU trials on disk.

A :class:`Motion` holds one column per channel of its skeleton (:attr:`AsfSkeleton.channels`):
rotations in degrees, root translations in metres, in the ASF's own y-up frame.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import re
from pathlib import Path
from typing import NamedTuple

import numpy as np
from jaxtyping import Float

from jaxskel.errors import InputError, ParseError
from jaxskel.mocap._text import is_count, read_lines
from jaxskel.mocap.asf import TRANSLATION_DOFS, AsfSkeleton, read_asf

CMU_FRAME_RATE = 120.0
# Frame numbers must fit the int64 arrays that check their order (10**18 < 2**63).
MAX_FRAME_DIGITS = 18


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

    def select(self, frames) -> Motion:
        """The motion restricted to ``frames`` (a slice or index array)."""
        values = self.values[frames]
        return Motion(values.reshape(-1, self.values.shape[1]), self.channels, self.frame_rate, self.path)


def check_channels(skeleton: AsfSkeleton, motion: Motion) -> None:
    """InputError unless ``motion`` has the channels of ``skeleton``."""
    if motion.channels != skeleton.channels:
        raise InputError(
            f"motion: expected the channels of skeleton '{skeleton.name}' ({len(skeleton.channels)} columns), "
            f"got {len(motion.channels)} different ones (motion {motion.path or ''} read for another skeleton?)"
        )


def zero_motion(skeleton: AsfSkeleton, n_frames: int = 1, frame_rate: float | int = CMU_FRAME_RATE) -> Motion:
    """The skeleton's zero pose (all angles 0, root at the ASF ``position``) for ``n_frames`` frames."""
    values = np.zeros((n_frames, len(skeleton.channels)))
    for k, d in enumerate(skeleton.root_order):
        if d in TRANSLATION_DOFS:
            values[:, k] = skeleton.root_position[TRANSLATION_DOFS.index(d)]
    return Motion(values, skeleton.channels, frame_rate)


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
            raise InputError(
                f"trial {trial!r}: expected the file {file} (layout <cmu_dir>/<subject>/<subject>.asf, <trial>.amc); not found"
            )
    skeleton = read_asf(asf)
    return skeleton, read_amc(amc, skeleton)


# ----------------------------------------------------------------------------------------------
# Writing


def write_amc(path: str | Path, skeleton: AsfSkeleton, motion: Motion) -> None:
    """Write ``motion`` as an AMC file (``:DEGREES``, ASF length units, frames numbered from 1)."""
    check_channels(skeleton, motion)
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


# ----------------------------------------------------------------------------------------------
# Reading


def read_amc(path: str | Path, skeleton: AsfSkeleton, frame_rate: float | int = CMU_FRAME_RATE) -> Motion:
    """Read an Acclaim motion file (``.amc``) for ``skeleton``; ``frame_rate`` in frames/s (CMU: 120).

    Requires a ``:DEGREES`` or ``:RADIANS`` header, consecutive frame numbers, and in every frame
    exactly one line per bone with dofs (the root included) with as many values as the bone has
    dofs, in any order. Bones without dofs may be listed with no values. Angles come out in degrees,
    root translations in metres. Any violation raises :class:`~jaxskel.errors.ParseError` naming the
    file, the line and the problem.
    """
    lines = read_lines(path)
    angle_unit, start = _amc_header(path, lines)
    body = _amc_body(path, lines, start)
    numbers, frame_rows = _frame_numbers(path, body)
    bones = _bone_lines(path, skeleton, body)
    _check_one_line_per_bone(path, skeleton, body, bones, numbers, frame_rows)
    flat = _amc_values(path, body, bones)
    values = _scatter(bones, flat, len(numbers))
    return Motion(_to_package_units(values, skeleton, angle_unit), skeleton.channels, float(frame_rate), str(path))


class _AmcBody(NamedTuple):
    """The non-empty lines after the header: stripped ``text``, 1-based ``lineno``, ``is_frame``."""

    text: list[str]
    lineno: np.ndarray
    is_frame: np.ndarray


class _BoneLines(NamedTuple):
    """The bone lines of an AMC body: their rows in the body, split tokens, point index and frame."""

    rows: np.ndarray
    split: list[list[str]]
    counts: np.ndarray  # values on each line
    bone_of: np.ndarray  # index in skeleton.point_names (0: root)
    frame_of: np.ndarray
    ndof: np.ndarray  # dofs of each point


def _amc_header(path, lines: list[str]) -> tuple[str, int]:
    """The angle unit (``"deg"`` or ``"rad"``) and the index of the first line after the header."""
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
        raise ParseError(
            path,
            "missing ':DEGREES' (or ':RADIANS') header before the first frame",
            start + 1 if start < len(lines) else None,
        )
    return angle_unit, start


def _amc_body(path, lines: list[str], start: int) -> _AmcBody:
    body = [s.strip() for s in lines[start:]]
    kept = [k for k, s in enumerate(body) if s]
    if not kept:
        raise ParseError(path, "no frames after the header", start + 1)
    text = [body[k] for k in kept]
    lineno = np.asarray(kept, dtype=np.int64) + start + 1
    is_frame = np.fromiter((is_count(s) for s in text), dtype=bool, count=len(text))
    if not is_frame[0]:
        raise ParseError(path, f"expected a frame number, got {text[0][:60]!r}", int(lineno[0]))
    return _AmcBody(text, lineno, is_frame)


def _frame_numbers(path, body: _AmcBody) -> tuple[np.ndarray, np.ndarray]:
    """The frame numbers (checked consecutive) and their rows in the body."""
    text, lineno = body.text, body.lineno
    frame_rows = np.flatnonzero(body.is_frame)
    too_long = [k for k in frame_rows if len(text[k].lstrip("0")) > MAX_FRAME_DIGITS]
    if too_long:
        k = too_long[0]
        raise ParseError(
            path, f"frame number: expected at most {MAX_FRAME_DIGITS} digits, got {text[k][:60]!r}", int(lineno[k])
        )
    numbers = np.array([int(text[k]) for k in frame_rows], dtype=np.int64)
    expected = numbers[0] + np.arange(len(numbers))
    bad = np.flatnonzero(numbers != expected)
    if bad.size:
        k = bad[0]
        raise ParseError(
            path,
            f"frame number {numbers[k]} follows frame {numbers[k - 1]} (expected {numbers[k - 1] + 1})",
            int(lineno[frame_rows[k]]),
        )
    return numbers, frame_rows


def _bone_lines(path, skeleton: AsfSkeleton, body: _AmcBody) -> _BoneLines:
    """The bone lines, each naming a point of ``skeleton`` and giving as many values as it has dofs."""
    rows = np.flatnonzero(~body.is_frame)
    split = [body.text[k].split() for k in rows]
    names = [p[0] for p in split]
    counts = np.fromiter((len(p) - 1 for p in split), dtype=np.int64, count=len(split))
    index = {n: i for i, n in enumerate(skeleton.point_names)}
    bone_of = np.fromiter((index.get(n, -1) for n in names), dtype=np.int64, count=len(names))
    unknown = np.flatnonzero(bone_of < 0)
    if unknown.size:
        k = unknown[0]
        raise ParseError(
            path,
            f"bone '{names[k]}' is not in the skeleton {skeleton.path or skeleton.name}",
            int(body.lineno[rows[k]]),
        )
    ndof = np.array([len(skeleton.root_order)] + [len(b.dof) for b in skeleton.bones], dtype=np.int64)
    wrong = np.flatnonzero(counts != ndof[bone_of])
    if wrong.size:
        k = wrong[0]
        dofs = skeleton.root_order if bone_of[k] == 0 else skeleton.bones[bone_of[k] - 1].dof
        raise ParseError(
            path,
            f"bone '{names[k]}': expected {ndof[bone_of[k]]} values ({' '.join(dofs) or 'no dofs'}), got {counts[k]}",
            int(body.lineno[rows[k]]),
        )
    frame_of = np.cumsum(body.is_frame)[rows] - 1
    return _BoneLines(rows, split, counts, bone_of, frame_of, ndof)


def _check_one_line_per_bone(
    path, skeleton: AsfSkeleton, body: _AmcBody, bones: _BoneLines, numbers, frame_rows
) -> None:
    """No bone twice in a frame, and every bone with dofs in every frame."""
    point_names = skeleton.point_names
    n_frames, n_points = len(numbers), len(point_names)
    slot = bones.frame_of * n_points + bones.bone_of
    order = np.argsort(slot, kind="stable")
    dup = np.flatnonzero(np.diff(slot[order]) == 0)
    if dup.size:
        k = order[dup[0] + 1]
        raise ParseError(
            path,
            f"bone '{bones.split[k][0]}' appears twice in frame {numbers[bones.frame_of[k]]}",
            int(body.lineno[bones.rows[k]]),
        )
    present = np.zeros((n_frames, n_points), dtype=bool)
    present[bones.frame_of, bones.bone_of] = True
    missing = ~present & (bones.ndof > 0)[None, :]
    if missing.any():
        f = int(np.flatnonzero(missing.any(axis=1))[0])
        absent = [point_names[i] for i in np.flatnonzero(missing[f])]
        what = "truncated file? " if f == n_frames - 1 else ""
        raise ParseError(
            path, f"{what}frame {numbers[f]} lacks bone(s) {', '.join(absent)}", int(body.lineno[frame_rows[f]])
        )


def _amc_values(path, body: _AmcBody, bones: _BoneLines) -> np.ndarray:
    """All values of the bone lines in file order, checked finite."""
    tokens = list(itertools.chain.from_iterable(p[1:] for p in bones.split))
    try:
        flat = np.array(tokens, dtype=np.float64)
    except ValueError:
        flat = None
    if flat is None or not np.all(np.isfinite(flat)):
        for k, p in enumerate(bones.split):
            try:
                if not all(math.isfinite(float(t)) for t in p[1:]):
                    raise ValueError
            except ValueError:
                raise ParseError(
                    path,
                    f"bone '{p[0]}': expected finite numbers, got {' '.join(p[1:])!r}",
                    int(body.lineno[bones.rows[k]]),
                ) from None
        if flat is None:  # NumPy refused a token that float() reads
            raise ParseError(path, "bone lines: expected numbers")
    return flat


def _scatter(bones: _BoneLines, flat: np.ndarray, n_frames: int) -> np.ndarray:
    """(F, D) values: each line's values in its frame's row, from its bone's first column on."""
    ndof, counts = bones.ndof, bones.counts
    first_col = np.concatenate([[0], np.cumsum(ndof)[:-1]])
    n_cols = int(ndof.sum())
    starts = bones.frame_of * n_cols + first_col[bones.bone_of]
    within = np.arange(len(flat)) - np.repeat(np.cumsum(counts) - counts, counts)
    values = np.empty(n_frames * n_cols)
    values[np.repeat(starts, counts) + within] = flat
    return values.reshape(n_frames, n_cols)


def _to_package_units(values: np.ndarray, skeleton: AsfSkeleton, angle_unit: str) -> np.ndarray:
    """Rotations in degrees, translations in metres (in place)."""
    is_translation = np.array([d in TRANSLATION_DOFS for _, d in skeleton.channels])
    if angle_unit == "rad":
        values[:, ~is_translation] = np.rad2deg(values[:, ~is_translation])
    values[:, is_translation] *= skeleton.length_scale
    return values
