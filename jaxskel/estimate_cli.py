"""``jaxskel estimate``: skeletons from your own calibrated cameras and silhouette masks.

Input: a rig (a rig YAML file, or a folder of ``<camera>/config.xml`` OpenCV calibrations) and a
folder of masks ``<camera>/<frame>.png`` (camera folder names as the rig's camera names; frames
matched by file name across cameras). A pixel is foreground when its value exceeds ``threshold``
(default 0: any non-zero pixel; lossy JPEG masks want about 127). When every camera folder holds
exactly one mask, the masks form one frame whatever their names (as in data sets that name each
camera's mask differently). Output: ``joints.json`` and ``joints.csv`` (metres, the package's z-up
world: for an OpenCV rig, the calibration's world rotated so that ``up_axis`` is +z), and a figure
per frame.
"""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from jaxskel import calib, camera, viz
from jaxskel.errors import InputError, ParseError
from jaxskel.skeleton import JOINT_INDEX, JOINTS, Template

_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def load_rig_any(path: Path, up_axis: str = "z") -> camera.Rig:
    """A rig YAML file, or a folder of OpenCV calibrations (``up_axis`` says which of its axes is up)."""
    path = Path(path)
    if path.is_dir():
        return calib.load_opencv_rig(path, up_axis=up_axis)
    if path.is_file():
        return calib.load_rig(path)
    raise InputError(f"--rig: expected a rig YAML file or a folder of <camera>/config.xml, got {path} (not found)")


def read_mask(path: Path, threshold: int = 0) -> np.ndarray:
    """A mask image as bool (H, W): True where the (grey) value exceeds ``threshold``."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            values = np.asarray(image.convert("L"))
    # Pillow reports a corrupt PNG chunk as SyntaxError and a huge image as DecompressionBombError.
    except (OSError, UnidentifiedImageError, SyntaxError, ValueError, Image.DecompressionBombError) as err:
        raise ParseError(path, f"unreadable image ({err})") from None
    if values.size == 0:
        raise ParseError(path, "empty image")
    return values > threshold


def load_silhouette_folder(
    folder: Path, rig: camera.Rig, threshold: int = 0, pattern: str = "*"
) -> tuple[list[str], np.ndarray]:
    """(frame names, silhouettes (F, C, H, W) bool) from ``<folder>/<camera>/<frame>.<ext>``.

    ``pattern`` (a glob) selects the mask files in each camera folder."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"--silhouettes: expected a folder of <camera>/<frame>.png masks, got {folder} (not found)")
    per_camera = {}
    for name in rig.names:
        cam_dir = folder / name
        if not cam_dir.is_dir():
            raise InputError(f"--silhouettes: expected a sub-folder {cam_dir} for rig camera '{name}'")
        files = sorted(p for p in cam_dir.glob(pattern) if p.suffix.lower() in _IMAGE_SUFFIXES and _is_mask(p))
        if not files:
            raise InputError(f"--silhouettes: no mask images matching {pattern!r} in {cam_dir}")
        per_camera[name] = {p.stem: p for p in files}
    if all(len(files) == 1 for files in per_camera.values()):
        frames = ["frame0"]
        paths = [[next(iter(per_camera[n].values()))] for n in rig.names]
    else:
        frames = sorted(set.intersection(*(set(f) for f in per_camera.values())))
        if not frames:
            raise InputError(f"--silhouettes: no frame name is present in every camera folder of {folder}")
        paths = [[per_camera[n][f] for f in frames] for n in rig.names]
    H, W = rig.image_shape
    out = np.zeros((len(frames), len(rig), H, W), dtype=bool)
    for c, camera_paths in enumerate(paths):
        for f, path in enumerate(camera_paths):
            mask = read_mask(path, threshold)
            if mask.shape != (H, W):
                raise InputError(
                    f"{path}: expected a {W}x{H} mask (the rig's image size), got {mask.shape[1]}x{mask.shape[0]}"
                )
            out[f, c] = mask
    return frames, out


def _is_mask(path: Path) -> bool:
    # Calibration folders also hold video and background frames; masks are the other images.
    return not path.stem.startswith(("video_frame", "background_frame"))


def stature_template(height: float) -> Template:
    """The built-in skeleton's template scaled to a subject of ``height`` metres."""
    from jaxskel import builtin, skeleton

    if not (0.5 < height < 2.5):
        raise InputError(f"--height: expected a stature in metres between 0.5 and 2.5, got {height}")
    base = skeleton.template_from_asf(builtin.builtin_skeleton())
    rest = base.rest_positions
    stature = rest[JOINT_INDEX["Head"], 2] - min(rest[JOINT_INDEX["FootL"], 2], rest[JOINT_INDEX["FootR"], 2])
    return Template(rest * (height / stature), name=f"builtin scaled to {height:.2f} m")


def estimate_folder(
    rig: Path,
    silhouettes: Path,
    out_dir: Path,
    up_axis: str = "z",
    subject_height: float = 1.75,
    figures: bool = True,
    threshold: int = 0,
    pattern: str = "*",
    head_at_top: bool = False,
) -> list[dict]:
    # Inputs are checked before the pipeline (and JAX) is imported, so a typo fails at once.
    rig_obj = load_rig_any(rig, up_axis)
    frames, masks = load_silhouette_folder(silhouettes, rig_obj, threshold, pattern)
    template = stature_template(subject_height)
    from jaxskel import pipeline

    options = pipeline.PipelineOptions()
    if head_at_top:
        # The paper's §3.1 assumption: the highest voxel is the top of the head (no raised hands).
        options = dataclasses.replace(options, match=dataclasses.replace(options.match, head_candidates=1))
    estimator = pipeline.PoseEstimator(rig_obj, template, options)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    records: list[dict[str, Any]] = []
    for name, frame in zip(frames, masks):
        result = estimator(frame)
        joints = None if result.joints is None else result.joints
        records.append(
            {
                "frame": name,
                "status": result.status,
                "joints": None if joints is None else {j: [float(v) for v in joints[k]] for k, j in enumerate(JOINTS)},
                "times_ms": result.times_ms,
            }
        )
        print(
            f"{name}: {result.status}"
            + (
                ""
                if joints is None
                else f", head at {joints[0, 2]:.2f} m, feet at {joints[JOINT_INDEX['FootL'], 2]:.2f} / {joints[JOINT_INDEX['FootR'], 2]:.2f} m"
            )
        )
        if figures:
            occupied = None
            if result.occupancy is not None and result.grid is not None:
                occupied = result.grid.index_to_world(np.argwhere(result.occupancy))
            labels = (
                None
                if result.labels is None
                else {j: result.labels.node(j) for j in ("Head", "HandL", "HandR", "FootL", "FootR", "Neck", "Pelvis")}
            )
            viz.frame_figure(
                out_dir / "figures" / f"{name}.png",
                silhouettes=frame,
                occupied_points=occupied,
                graph=result.graph,
                labels=labels,
                joints=joints,
                title=f"{name}: {result.status}",
                n_views=min(4, len(rig_obj)),
            )
    (out_dir / "joints.json").write_text(json.dumps(records, indent=2) + "\n")
    with open(out_dir / "joints.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["frame", "status"] + [f"{j}_{a}" for j in JOINTS for a in "xyz"])
        for r in records:
            values = (
                [""] * (3 * len(JOINTS))
                if r["joints"] is None
                else [f"{v:.5f}" for j in JOINTS for v in r["joints"][j]]
            )
            writer.writerow([r["frame"], r["status"]] + values)
    return records
