"""Fuzz pass over the file readers: truncations, byte flips, token and line edits of real files.

Every case must end in a parsed (and usable) result or in the package's ParseError naming the file,
never in another exception (IndexError, OverflowError, UnicodeDecodeError, numpy's ValueError...).

Sources: the CMU skeleton 02.asf, the first frames of the CMU trial 02_05.amc, a BVH written by
``mocap.write_bvh(asf_to_bvh(...))`` from them, an OpenCV calibration of the real 4-camera data, a
rig YAML written by ``calib.save_rig`` and a PNG mask. Hypothesis draws the edits with a fixed
seed (``derandomize=True``) and a bounded number of examples, so every run tests the same cases.

Each reader runs twice: with the test session's runtime annotation checks (an annotation that does
not fit what a reader passes on shows up as a TypeError here) and without them, as in a user's
session.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import jaxtyping
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from jaxskel import calib, camera, estimate_cli, mocap
from jaxskel.errors import ParseError

INFOMCV = "infomcv_voxel_4cam"
INFOMCV_SIZE = (644, 486)
AMC_FRAMES = 3  # frames of 02_05.amc kept for the fuzzed AMC (and the BVH written from them)
# Per reader and mode: 6 readers x 2 modes x 60 = 720 edited files, a few seconds. A deeper search:
# JAXSKEL_FUZZ_EXAMPLES=2000 pytest tests/test_fuzz.py
EXAMPLES = int(os.environ.get("JAXSKEL_FUZZ_EXAMPLES", "60"))

# Tokens the edits drop into a file: numbers the readers must refuse or survive, the keywords of
# each format, and bytes that are not UTF-8 ('²' is a digit to str.isdigit but not to int()).
TOKENS = [
    b"",
    b"nan",
    b"-nan",
    b"inf",
    b"-inf",
    b".inf",
    b".nan",
    b"1e999",
    b"-1",
    b"0",
    b"-0",
    b"1e-320",
    b"9" * 25,
    b"x",
    b"0x10",
    b"\xc2\xb2",
    b"\xff",
    b"\x00",
    b"{",
    b"}",
    b"(",
    b")",
    b"[",
    b"]",
    b"~",
    b":root",
    b":bonedata",
    b":hierarchy",
    b"begin",
    b"end",
    b"root",
    b"dof",
    b"limits",
    b":DEGREES",
    b"JOINT",
    b"End",
    b"Site",
    b"ROOT",
    b"OFFSET",
    b"CHANNELS",
    b"MOTION",
    b"Frames:",
    b"Time:",
    b"<data>",
    b"</data>",
    b"<rows>",
    b"&amp;",
    b"cameras:",
    b"- ",
    b"K:",
    b"width:",
    b"*a",
    b"&a",
]

SETTINGS = settings(
    max_examples=EXAMPLES,
    derandomize=True,
    database=None,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)

_at = st.floats(0.0, 1.0, exclude_max=True)  # a position, as a fraction of the file's length
EDIT = st.one_of(
    st.tuples(st.just("truncate"), _at),
    st.tuples(st.just("flip"), _at, st.integers(0, 7)),
    st.tuples(st.just("byte"), _at, st.integers(0, 255)),
    st.tuples(st.just("delete"), _at, st.integers(1, 40)),
    st.tuples(st.just("repeat"), _at, st.integers(1, 40)),
    st.tuples(st.just("token"), _at, st.sampled_from(TOKENS)),
    st.tuples(st.just("line"), _at, _at, st.sampled_from(["delete", "repeat", "swap"])),
)
EDITS = st.lists(EDIT, min_size=1, max_size=4)


def apply_edits(data: bytes, edits) -> bytes:
    """``data`` with each edit applied in turn (positions scale with the current length)."""
    for edit in edits:
        kind, where = edit[0], edit[1]
        n = len(data)
        if n == 0:
            break
        i = min(int(where * n), n - 1)
        if kind == "truncate":
            data = data[:i]
        elif kind == "flip":
            data = data[:i] + bytes([data[i] ^ (1 << edit[2])]) + data[i + 1 :]
        elif kind == "byte":
            data = data[:i] + bytes([edit[2]]) + data[i + 1 :]
        elif kind == "delete":
            data = data[:i] + data[i + edit[2] :]
        elif kind == "repeat":
            data = data[:i] + data[i : i + edit[2]] + data[i:]
        elif kind == "token":  # replace the whitespace-separated token at i
            parts = re.split(rb"(\s+)", data)
            words = [k for k, p in enumerate(parts) if p.strip()]
            if words:
                parts[words[min(int(where * len(words)), len(words) - 1)]] = edit[2]
                data = b"".join(parts)
        else:  # a whole line deleted, repeated or swapped with another
            lines = data.split(b"\n")
            a, b = (min(int(f * len(lines)), len(lines) - 1) for f in (where, edit[2]))
            if edit[3] == "delete":
                del lines[a]
            elif edit[3] == "repeat":
                lines.insert(a, lines[b])
            else:
                lines[a], lines[b] = lines[b], lines[a]
            data = b"\n".join(lines)
    return data


@pytest.fixture(params=["checked", "unchecked"])
def mode(request):
    """With and without the runtime annotation checks (see the module docstring)."""
    before = jaxtyping.config.jaxtyping_disable
    jaxtyping.config.update("jaxtyping_disable", request.param == "unchecked")
    yield request.param
    jaxtyping.config.update("jaxtyping_disable", before)


# ----------------------------------------------------------------------------------------------
# The sources and how each is read and checked


@pytest.fixture(scope="module")
def cmu_sources(cmu_dir, tmp_path_factory):
    """(02.asf bytes, a few frames of 02_05.amc, the BVH of those frames, the skeleton)."""
    asf = (cmu_dir / "02" / "02.asf").read_bytes()
    skeleton = mocap.read_asf(cmu_dir / "02" / "02.asf")
    lines = (cmu_dir / "02" / "02_05.amc").read_bytes().split(b"\n")
    end = next(k for k, line in enumerate(lines) if line.strip() == str(AMC_FRAMES + 1).encode())
    amc = b"\n".join(lines[:end]) + b"\n"
    folder = tmp_path_factory.mktemp("sources")
    (folder / "02_05_head.amc").write_bytes(amc)
    motion = mocap.read_amc(folder / "02_05_head.amc", skeleton)
    assert motion.n_frames == AMC_FRAMES
    mocap.write_bvh(folder / "02_05_head.bvh", mocap.asf_to_bvh(skeleton, motion))
    return asf, amc, (folder / "02_05_head.bvh").read_bytes(), skeleton


def check_asf(path: Path, _):
    skeleton = mocap.read_asf(path)
    positions, names = mocap.rest_positions(skeleton)
    assert np.all(np.isfinite(positions)) and len(names) == len(skeleton.bones) + 1


def check_amc(path: Path, skeleton):
    motion = mocap.read_amc(path, skeleton)
    assert motion.n_frames >= 1 and np.all(np.isfinite(motion.values))
    positions, _ = mocap.forward_kinematics(skeleton, motion)
    assert positions.shape[0] == motion.n_frames


def check_bvh(path: Path, _):
    bvh = mocap.read_bvh(path)
    assert np.all(np.isfinite(bvh.values)) and np.all(np.isfinite(bvh.offsets))
    positions, _ = mocap.bvh_forward_kinematics(bvh, length_scale=0.01)
    assert positions.shape == (bvh.n_frames, len(bvh.names), 3)


def check_xml(path: Path, _):
    c = calib.load_opencv_camera(path, image_size=INFOMCV_SIZE)
    assert np.all(np.isfinite(c.K)) and c.width > 0


def check_rig(path: Path, _):
    rig = calib.load_rig(path)
    assert len(rig) >= 1 and all(np.all(np.isfinite(c.R)) for c in rig.cameras)


def check_mask(path: Path, _):
    mask = estimate_cli.read_mask(path)
    assert mask.dtype == bool and mask.ndim == 2 and mask.size > 0


def fuzz_one(folder: Path, name: str, data: bytes, check, context) -> str:
    """Write ``data`` as ``folder/name`` and read it: 'parsed' or 'error' (a ParseError naming it)."""
    path = folder / name
    path.write_bytes(data)
    try:
        check(path, context)
    except ParseError as err:
        assert err.path == str(path), str(err)
        assert str(err).startswith(str(path)) and err.problem, str(err)
        # CR, LF and CRLF all end a line (the readers accept each)
        n_lines = len(data.replace(b"\r\n", b"\n").replace(b"\r", b"\n").split(b"\n"))
        assert err.line is None or 1 <= err.line <= n_lines + 1, str(err)
        return "error"
    return "parsed"


# ----------------------------------------------------------------------------------------------
# Hypothesis: random edits


@SETTINGS
@given(edits=EDITS)
def test_fuzz_asf(cmu_sources, mode, tmp_path, edits):
    asf, _, _, _ = cmu_sources
    fuzz_one(tmp_path, "02.asf", apply_edits(asf, edits), check_asf, None)


@SETTINGS
@given(edits=EDITS)
def test_fuzz_amc(cmu_sources, mode, tmp_path, edits):
    _, amc, _, skeleton = cmu_sources
    fuzz_one(tmp_path, "02_05.amc", apply_edits(amc, edits), check_amc, skeleton)


@SETTINGS
@given(edits=EDITS)
def test_fuzz_bvh(cmu_sources, mode, tmp_path, edits):
    _, _, bvh, _ = cmu_sources
    fuzz_one(tmp_path, "02_05.bvh", apply_edits(bvh, edits), check_bvh, None)


@pytest.fixture(scope="module")
def xml_source(silhouettes_dir):
    return (silhouettes_dir / INFOMCV / "cam1" / "config.xml").read_bytes()


@SETTINGS
@given(edits=EDITS)
def test_fuzz_opencv_xml(xml_source, mode, tmp_path, edits):
    fuzz_one(tmp_path, "config.xml", apply_edits(xml_source, edits), check_xml, None)


@pytest.fixture(scope="module")
def rig_source(tmp_path_factory):
    path = tmp_path_factory.mktemp("rig") / "rig.yaml"
    rig = camera.ring_rig(n_cameras=2)
    distorted = camera.look_at_camera((0, 4, 2), (0, 0, 1), name="d", dist=(-0.2, 0.05, 1e-3, -1e-3, 0.01))
    calib.save_rig(camera.Rig(rig.cameras + (distorted,)), path)
    return path.read_bytes()


@SETTINGS
@given(edits=EDITS)
def test_fuzz_rig_yaml(rig_source, mode, tmp_path, edits):
    fuzz_one(tmp_path, "rig.yaml", apply_edits(rig_source, edits), check_rig, None)


@pytest.fixture(scope="module")
def png_source(tmp_path_factory):
    path = tmp_path_factory.mktemp("png") / "mask.png"
    mask = np.zeros((24, 32), np.uint8)
    mask[4:20, 10:22] = 255  # a rectangle of foreground
    Image.fromarray(mask).save(path)
    return path.read_bytes()


@SETTINGS
@given(edits=EDITS)
def test_fuzz_mask_png(png_source, mode, tmp_path, edits):
    fuzz_one(tmp_path, "mask.png", apply_edits(png_source, edits), check_mask, None)


# ----------------------------------------------------------------------------------------------
# Systematic truncations: at evenly spaced bytes and right after every line break


def _cuts(data: bytes, n: int) -> list[int]:
    evenly = np.linspace(0, len(data), n, dtype=int).tolist()
    breaks = [k + 1 for k in range(len(data)) if data[k : k + 1] == b"\n"]
    return sorted(set(evenly + breaks[:: max(1, len(breaks) // n)]))


def test_truncations_of_cmu_files(cmu_sources, tmp_path):
    asf, amc, bvh, skeleton = cmu_sources
    for name, data, check, context in (
        ("02.asf", asf, check_asf, None),
        ("02_05.amc", amc, check_amc, skeleton),
        ("02_05.bvh", bvh, check_bvh, None),
    ):
        outcomes = [fuzz_one(tmp_path, name, data[:cut], check, context) for cut in _cuts(data, 40)]
        assert outcomes[-1] == "parsed" and "error" in outcomes, name  # the whole file parses


def test_truncations_of_the_whole_cmu_amc(cmu_dir, tmp_path):
    # the real 02_01.amc (343 frames), cut at a few places: cut inside a frame -> error; cut at a
    # frame's start -> the frames before it
    skeleton = mocap.read_asf(cmu_dir / "02" / "02.asf")
    data = (cmu_dir / "02" / "02_01.amc").read_bytes()
    for cut in np.linspace(len(data) // 10, len(data) - 1, 6, dtype=int):
        fuzz_one(tmp_path, "02_01.amc", data[:cut], check_amc, skeleton)


def test_truncations_of_calibration_rig_and_mask(xml_source, rig_source, png_source, tmp_path):
    for name, data, check in (
        ("config.xml", xml_source, check_xml),
        ("rig.yaml", rig_source, check_rig),
        ("mask.png", png_source, check_mask),
    ):
        outcomes = [fuzz_one(tmp_path, name, data[:cut], check, None) for cut in _cuts(data, 40)]
        assert outcomes[-1] == "parsed" and "error" in outcomes, name


def test_the_edits_are_applied():
    data = b"alpha beta\ngamma delta\n"
    assert apply_edits(data, [("truncate", 0.5)]) == data[:11]
    assert apply_edits(data, [("flip", 0.0, 0)]) == b"`lpha beta\ngamma delta\n"
    assert apply_edits(data, [("token", 0.3, b"nan")]) == b"alpha nan\ngamma delta\n"
    assert apply_edits(data, [("line", 0.0, 0.5, "swap")]) == b"gamma delta\nalpha beta\n"
    assert apply_edits(data, [("delete", 0.0, 6)]) == b"beta\ngamma delta\n"
