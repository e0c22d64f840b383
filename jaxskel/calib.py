"""Calibration files: this package's rig YAML (metres, z up) and OpenCV FileStorage XML calibrations.

Rig YAML (:func:`save_rig`, :func:`load_rig`; an example is ``configs/rigs/ring4.yaml``)::

    format: jaxskel-rig        # RIG_FORMAT, required
    version: 1                 # RIG_VERSION, required
    units: metres              # optional; "metres" is the only unit accepted
    cameras:                   # required, a non-empty list; every camera has the same image size
    - name: cam0               # required, any string
      width: 640               # required, pixels (a positive integer)
      height: 480              # required, pixels (a positive integer)
      K: [[fx, s, cx], [0, fy, cy], [0, 0, 1]]   # required, pixels
      R: [[...], [...], [...]]                   # required, world -> camera rotation (det +1)
      t: [tx, ty, tz]                            # required, metres
      dist: [k1, k2, p1, p2, k3]                 # optional (default: no distortion)

The conventions are those of :mod:`jaxskel.camera` (OpenCV's): the world is in metres with z up
(floor at z = 0); a world point ``X`` is at ``x_c = R @ X + t`` in the camera, which looks along
+z_c with x_c to the right and y_c down; pixel ``(u, v)`` = (column, row) with pixel centres at
integers; ``dist`` are OpenCV's radial-tangential coefficients. :func:`save_rig` writes floats with
Python's shortest round-tripping repr, so a saved rig loads back bit for bit. A malformed file
raises :class:`~jaxskel.errors.ParseError` naming the file, the line and the problem.

OpenCV XML (:func:`load_opencv_camera`, :func:`load_opencv_rig`): one FileStorage file per camera
with ``CameraMatrix``, ``DistortionCoeffs``, ``Rotation`` (Rodrigues vector or matrix) and
``Translation`` in millimetres (:data:`OPENCV_LENGTH_UNIT`); the file's world is turned to z up
with :func:`up_axis_rotation` and :func:`rotate_world`.
"""

from __future__ import annotations

import dataclasses
import math
import re
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal, cast, overload

import numpy as np
from jaxtyping import Float

from jaxskel.camera import Camera, Rig, Vector, check_in_front
from jaxskel.errors import InputError, ParseError

# --------------------------------------------------------------------------------------------
# Rig files: YAML (this package's own format, metres)
# --------------------------------------------------------------------------------------------

RIG_FORMAT = "jaxskel-rig"
RIG_VERSION = 1


def _read_text(path: Path, what: str) -> str:
    """The UTF-8 text of ``path``; unreadable files and other encodings raise :class:`ParseError`."""
    try:
        data = path.read_bytes()
    except OSError as error:
        raise ParseError(path, f"cannot read the {what} ({error.strerror})") from error
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as error:
        line = data.count(b"\n", 0, error.start) + 1
        raise ParseError(
            path, f"expected UTF-8 text, got the byte 0x{data[error.start]:02x} ({error.reason})", line
        ) from None


def save_rig(rig: Rig, path: str | Path) -> Path:
    """Write ``rig`` as YAML: ``K``, ``R``, ``t`` (metres), ``dist``, ``width``, ``height``, ``name`` per camera.

    Floats are written with Python's shortest round-tripping repr, so :func:`load_rig` gives the
    same numbers bit for bit.
    """
    import yaml

    document = {
        "format": RIG_FORMAT,
        "version": RIG_VERSION,
        "units": "metres",
        "cameras": [
            {
                "name": c.name,
                "width": c.width,
                "height": c.height,
                "K": c.K.tolist(),
                "R": c.R.tolist(),
                "t": c.t.tolist(),
                "dist": c.dist.tolist(),
            }
            for c in rig.cameras
        ],
    }
    path = Path(path)
    path.write_text(yaml.safe_dump(document, sort_keys=False, default_flow_style=None))
    return path


def load_rig(path: str | Path) -> Rig:
    """Read a rig written by :func:`save_rig`; a malformed file raises :class:`ParseError`."""
    import yaml

    path = Path(path)
    text = _read_text(path, "rig file")
    try:
        document = yaml.safe_load(text)
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        raise ParseError(
            path, f"invalid YAML: {getattr(error, 'problem', error)}", None if mark is None else mark.line + 1
        ) from error
    top, entry_lines = _rig_lines(text)
    if not isinstance(document, dict) or document.get("format") != RIG_FORMAT:
        raise ParseError(
            path,
            f"expected a mapping with format: {RIG_FORMAT}, got {type(document).__name__}"
            + ("" if not isinstance(document, dict) else f" with format {document.get('format')!r}"),
            top.get("format"),
        )
    if document.get("version") != RIG_VERSION:
        raise ParseError(path, f"expected version {RIG_VERSION}, got {document.get('version')!r}", top.get("version"))
    if document.get("units", "metres") != "metres":
        raise ParseError(path, f"expected units: metres, got {document.get('units')!r}", top.get("units"))
    entries = document.get("cameras")
    if not isinstance(entries, list) or not entries:
        raise ParseError(path, "expected a non-empty list under 'cameras'", top.get("cameras"))
    cameras = []
    for i, entry in enumerate(entries):
        lines = entry_lines[i] if i < len(entry_lines) else {}
        if not isinstance(entry, dict):
            raise ParseError(path, f"cameras[{i}]: expected a mapping, got {type(entry).__name__}", lines.get(None))
        missing = [key for key in ("name", "width", "height", "K", "R", "t") if key not in entry]
        if missing:
            raise ParseError(path, f"cameras[{i}]: missing key(s) {missing}", lines.get(None))
        fields: dict[str, Any] = {}
        for key in ("K", "R", "t", "dist"):
            try:
                fields[key] = np.array(entry.get(key, [0.0] * 5), dtype=np.float64)
            except (TypeError, ValueError):
                raise ParseError(
                    path,
                    f"cameras[{i}].{key}: expected an array of numbers, got {repr(entry[key])[:120]}",
                    lines.get(key, lines.get(None)),
                ) from None
        for key in ("width", "height"):
            value = entry[key]
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ParseError(
                    path,
                    f"cameras[{i}].{key}: expected a positive integer number of pixels, got {value!r}",
                    lines.get(key, lines.get(None)),
                )
            fields[key] = value
        try:
            cameras.append(Camera(name=str(entry["name"]), **fields))
        except InputError as error:
            field = re.search(r"'\.(\w+):", str(error))  # Camera's messages read "Camera 'name'.field: ..."
            raise ParseError(
                path, f"cameras[{i}]: {error}", lines.get(field and field.group(1), lines.get(None))
            ) from error
    try:
        return Rig(tuple(cameras))
    except InputError as error:
        odd = next(
            (i for i, c in enumerate(cameras) if (c.width, c.height) != (cameras[0].width, cameras[0].height)), None
        )
        line = (
            None
            if odd is None or odd >= len(entry_lines)
            else entry_lines[odd].get("width", entry_lines[odd].get(None))
        )
        raise ParseError(path, str(error), line) from error


def _rig_lines(text: str) -> tuple[dict, list[dict]]:
    """1-based lines of a rig file's top-level keys, and of each camera entry (key None) and its keys."""
    import yaml

    def key_lines(node) -> dict:
        return {k.value: k.start_mark.line + 1 for k, _ in node.value if isinstance(k, yaml.ScalarNode)}

    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError:
        return {}, []
    if not isinstance(root, yaml.MappingNode):
        return {}, []
    entries = []
    for key, value in root.value:
        if isinstance(key, yaml.ScalarNode) and key.value == "cameras" and isinstance(value, yaml.SequenceNode):
            for item in value.value:
                lines = key_lines(item) if isinstance(item, yaml.MappingNode) else {}
                entries.append({None: item.start_mark.line + 1, **lines})
    return key_lines(root), entries


# --------------------------------------------------------------------------------------------
# OpenCV FileStorage XML calibrations (translation in millimetres)
# --------------------------------------------------------------------------------------------

# OpenCV calibrations give the translation in the unit of the calibration target: millimetres.
OPENCV_LENGTH_UNIT = 1e-3

# Names under which calibration files are seen to store the image size (compared lower-case).
_WIDTH_NODES = ("image_width", "imagewidth", "width")
_HEIGHT_NODES = ("image_height", "imageheight", "height")
_SIZE_NODES = ("image_size", "imagesize", "size", "resolution")


def rodrigues(rvec: Float[np.ndarray, 3]) -> Float[np.ndarray, "3 3"]:
    """Rotation matrix of a Rodrigues (axis times angle, radians) vector, as OpenCV's ``cv::Rodrigues``."""
    rvec = np.asarray(rvec, dtype=np.float64)
    with np.errstate(over="ignore"):
        theta = float(np.linalg.norm(rvec))
    if not math.isfinite(theta):
        raise InputError(f"rodrigues.rvec: expected a rotation vector of finite length (radians), got {rvec.tolist()}")
    if theta < 1e-15:
        return np.eye(3)
    k = rvec / theta
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return math.cos(theta) * np.eye(3) + (1 - math.cos(theta)) * np.outer(k, k) + math.sin(theta) * cross


def _line_of(text: str, tag: str) -> int | None:
    at = text.find(f"<{tag}")
    return None if at < 0 else text.count("\n", 0, at) + 1


def _find(root: ET.Element, names: Sequence[str]) -> ET.Element | None:
    wanted = {n.lower() for n in names}
    for child in root:
        if child.tag.lower() in wanted:
            return child
    return None


@overload
def _read_node(root: ET.Element, tag: str, path: Path, text: str, required: Literal[True] = ...) -> np.ndarray: ...
@overload
def _read_node(root: ET.Element, tag: str, path: Path, text: str, required: bool) -> np.ndarray | None: ...


def _read_node(root: ET.Element, tag: str, path: Path, text: str, required: bool = True) -> np.ndarray | None:
    """A FileStorage node as a float array: an ``opencv-matrix`` (rows x cols) or a list of numbers."""
    node = _find(root, (tag,))
    if node is None:
        if required:
            raise ParseError(path, f"missing node <{tag}> under <{root.tag}>")
        return None
    line = _line_of(text, node.tag)
    data = node.find("data")
    raw = (data.text if data is not None else node.text) or ""
    try:
        values = np.array([float(v) for v in raw.split()], dtype=np.float64)
    except ValueError as error:
        raise ParseError(path, f"<{node.tag}>: expected numbers, got {raw.strip()[:60]!r}", line) from error
    if data is not None:
        try:
            # A missing <rows>/<cols> (None) raises the TypeError caught below.
            rows, cols = int(node.findtext("rows")), int(node.findtext("cols"))  # type: ignore[arg-type]
        except (TypeError, ValueError) as error:
            raise ParseError(path, f"<{node.tag}>: expected integer <rows> and <cols>", line) from error
        if rows <= 0 or cols <= 0:
            raise ParseError(path, f"<{node.tag}>: expected positive <rows> and <cols>, got {rows}x{cols}", line)
        if values.size != rows * cols:
            raise ParseError(
                path, f"<{node.tag}>: expected {rows}x{cols} = {rows * cols} numbers, got {values.size}", line
            )
        values = values.reshape(rows, cols)
    if not np.all(np.isfinite(values)):
        raise ParseError(path, f"<{node.tag}>: expected finite numbers, got {values.ravel().tolist()}", line)
    return values


def _pixels(text: str | None) -> int:
    """A whole, positive number of pixels written as an integer or a float ("640", "6.4e+02")."""
    try:
        value = float(text or "")
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0 and value == int(value)):
        raise ValueError(f"expected a positive whole number, got {(text or '').strip()!r}")
    return int(value)


def _image_size_from_xml(root: ET.Element, path: Path, text: str) -> tuple[int, int] | None:
    width, height = _find(root, _WIDTH_NODES), _find(root, _HEIGHT_NODES)
    size = _find(root, _SIZE_NODES)
    try:
        if width is not None and height is not None:
            return _pixels(width.text), _pixels(height.text)
        if size is not None:
            data = size.find("data")
            raw = ((data.text if data is not None else size.text) or "").split()
            if len(raw) == 2:
                return _pixels(raw[0]), _pixels(raw[1])
            raise ValueError(f"expected two numbers, got {len(raw)}")
    except ValueError as error:
        # Only a node that is there raises: one of them is not None.
        node = cast(ET.Element, size if size is not None else (width if width is not None else height))
        raise ParseError(
            path, f"<{node.tag}>: expected an image size in pixels ({error})", _line_of(text, node.tag)
        ) from error
    return None


def _parse_opencv_xml(path: Path):
    """(K, dist (5,), R, t in metres, image size from the file or None) of one FileStorage XML file."""
    text = _read_text(path, "calibration file")
    try:
        root = ET.fromstring(text)
    except ET.ParseError as error:
        raise ParseError(path, f"invalid XML ({error})", error.position[0]) from error
    K = _read_node(root, "CameraMatrix", path, text)
    if K.shape != (3, 3):
        raise ParseError(
            path, f"<CameraMatrix>: expected a 3x3 matrix, got shape {K.shape}", _line_of(text, "CameraMatrix")
        )
    dist = _read_node(root, "DistortionCoeffs", path, text, required=False)
    dist = np.zeros(5) if dist is None else dist.ravel()
    if dist.size < 4 or np.any(dist[5:] != 0):
        raise ParseError(
            path,
            f"<DistortionCoeffs>: expected 4 or 5 coefficients (k1, k2, p1, p2[, k3]), got {dist.tolist()}",
            _line_of(text, "DistortionCoeffs"),
        )
    dist = np.concatenate([dist[:5], np.zeros(5 - min(dist.size, 5))])
    rotation = _read_node(root, "Rotation", path, text)
    if rotation.size == 3:
        try:
            R = rodrigues(rotation.ravel())
        except InputError as error:
            raise ParseError(path, f"<Rotation>: {error}", _line_of(text, "Rotation")) from None
    elif rotation.shape == (3, 3):
        R = rotation
    else:
        raise ParseError(
            path,
            f"<Rotation>: expected a Rodrigues vector (3 numbers) or a 3x3 matrix, got shape {rotation.shape}",
            _line_of(text, "Rotation"),
        )
    translation = _read_node(root, "Translation", path, text)
    if translation.size != 3:
        raise ParseError(
            path, f"<Translation>: expected 3 numbers (mm), got {translation.size}", _line_of(text, "Translation")
        )
    return K, dist, R, translation.ravel() * OPENCV_LENGTH_UNIT, _image_size_from_xml(root, path, text)


def _opencv_camera(path: Path, name: str, image_size, fallback_size=None) -> Camera:
    K, dist, R, t, size = _parse_opencv_xml(path)
    if size is not None and image_size is not None and tuple(image_size) != size:
        raise InputError(f"camera '{name}' ({path}): image_size {tuple(image_size)} differs from the file's {size}")
    size = (
        size
        or (None if image_size is None else tuple(image_size))
        or (None if fallback_size is None else fallback_size())
    )
    if size is None:
        raise ParseError(
            path, "missing node <image_width>/<image_height> (or <image_size>), and no image size was given"
        )
    try:
        return Camera(K=K, R=R, t=t, width=size[0], height=size[1], dist=dist, name=name)
    except InputError as error:
        field = re.search(r"'\.(\w+):", str(error))  # Camera's messages read "Camera 'name'.field: ..."
        node = _FIELD_NODES.get(field and field.group(1))
        raise ParseError(
            path, str(error), None if node is None else _line_of(path.read_text(errors="replace"), node)
        ) from error


# The calibration node each Camera field comes from, for the line of an error.
_FIELD_NODES: dict[str | None, str] = {
    "K": "CameraMatrix",
    "R": "Rotation",
    "t": "Translation",
    "dist": "DistortionCoeffs",
}


def load_opencv_camera(
    xml_path: str | Path, name: str | None = None, image_size: tuple[int, int] | None = None
) -> Camera:
    """One camera from an OpenCV FileStorage XML calibration, in the file's own world frame.

    Reads ``CameraMatrix`` (3x3), ``DistortionCoeffs`` (4 or 5; missing = none), ``Rotation``
    (a Rodrigues vector, 3x1 or 1x3, or a 3x3 matrix) and ``Translation`` (millimetres, converted
    to metres). The image size ``(width, height)`` comes from the file (``image_width``/
    ``image_height`` or ``image_size`` nodes) or else from ``image_size``; neither raises. ``name``
    defaults to the name of the folder holding the file. Problems raise :class:`ParseError` naming
    the file and the node.
    """
    path = Path(xml_path)
    return _opencv_camera(path, path.parent.name if name is None else name, image_size)


def up_axis_rotation(up_axis: str) -> Float[np.ndarray, "3 3"]:
    """The proper rotation A (det +1) with ``A @ up = +z`` for a world whose up is ``up_axis``.

    ``up_axis`` is one of ``+x -x +y -y +z -z`` (sign optional for +). ``-z`` is 180 degrees about
    x (``diag(1, -1, -1)``), ``+y`` is +90 degrees about x, ``-y`` -90 degrees about x, ``+x`` -90
    degrees about y, ``-x`` +90 degrees about y, ``+z`` the identity.
    """
    rotations = {
        "+z": np.eye(3),
        "-z": np.diag([1.0, -1.0, -1.0]),
        "+y": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),
        "-y": np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]),
        "+x": np.array([[0.0, 0, -1], [0, 1, 0], [1, 0, 0]]),
        "-x": np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]]),
    }
    key = up_axis.strip().lower()
    key = key if key[:1] in "+-" else "+" + key
    if key not in rotations:
        raise InputError(f"up_axis: expected one of {sorted(rotations)}, got {up_axis!r}")
    return rotations[key]


def rotate_world(camera: Camera, A: Float[np.ndarray, "3 3"]) -> Camera:
    """The same camera in a world rotated by ``A`` (new world point ``X' = A @ X``)."""
    return dataclasses.replace(camera, R=camera.R @ np.asarray(A, dtype=np.float64).T)


def _natural_key(name: str):
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def _image_size_from_folder(folder: Path) -> tuple[int, int] | None:
    from PIL import Image

    for pattern in ("*.png", "*.jpg", "*.jpeg", "*.bmp"):
        for image in sorted(folder.glob(pattern)):
            with Image.open(image) as handle:
                return handle.size
    return None


def load_opencv_rig(
    folder: str | Path,
    up_axis: str = "-z",
    image_size: tuple[int, int] | None = None,
    config_name: str = "config.xml",
    capture_center: Vector = (0.0, 0.0, 0.0),
) -> Rig:
    """A rig from ``<folder>/<camera>/config.xml`` files, in this package's world frame (z up).

    Each sub-folder holding ``config_name`` is a camera named after the folder (natural order:
    cam1, cam2, ..., cam10). The file's world is rotated by :func:`up_axis_rotation` so that its
    ``up_axis`` becomes +z: the default ``-z`` (the INFOMCV checkerboard world, whose +z points into
    the floor) is a 180 degree rotation about x, which keeps the checkerboard origin and floor
    plane (z = 0) and turns heights above the floor positive. The image size (shared by all
    cameras, kept on each :class:`Camera`, ``rig.image_shape``) comes from the XML, else
    ``image_size`` ``(width, height)``, else the first image in the camera's folder (read with
    Pillow). Every camera must have ``capture_center`` (package frame, default the world origin)
    in front of it, else :class:`InputError` names the camera.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ParseError(folder, "expected a folder of camera sub-folders, got no such folder")
    configs = sorted(
        (d / config_name for d in folder.iterdir() if (d / config_name).is_file()),
        key=lambda p: _natural_key(p.parent.name),
    )
    if not configs:
        raise ParseError(folder, f"expected camera sub-folders holding {config_name}, found none")
    A = up_axis_rotation(up_axis)
    cameras = []
    for config in configs:
        camera = _opencv_camera(
            config, config.parent.name, image_size, lambda folder=config.parent: _image_size_from_folder(folder)
        )
        cameras.append(rotate_world(camera, A))
    try:
        check_in_front(cameras, capture_center)
        return Rig(tuple(cameras))
    except InputError as error:
        raise InputError(f"{error} (calibrations {folder}/<camera>/{config_name})") from None
