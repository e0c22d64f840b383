"""Batch evaluation of CMU (or built-in) sequences: chunks of frames run anywhere, results kept on disk.

A run is split into chunks of consecutive evaluated frames. Each chunk renders its frames from the
sequence's rig, runs the estimator and scores it against the mocap joints; its results are written
atomically to ``<out>/chunks/<sequence>/<first frame>.npz`` as soon as it finishes. When every chunk
of a sequence is there, the sequence's per-frame table ``<out>/frames/<sequence>.csv`` is written
(atomically too). A run that is interrupted and started again skips every chunk already on disk, so
it loses nothing and redoes nothing; its final metrics equal an uninterrupted run's.

Chunks run in local worker processes (the default), or on a Dask cluster.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import io
import math
import os
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from jaxskel import datasets
from jaxskel.config import ExperimentConfig
from jaxskel.errors import ConfigError, InputError
from jaxskel.skeleton import JOINTS

STAGES = ("carve", "scoop", "match", "fit", "total")
# Frames per chunk: the unit of work and of resumption. JAXSKEL_CHUNK_FRAMES overrides it (tests).
DEFAULT_CHUNK_FRAMES = int(os.environ.get("JAXSKEL_CHUNK_FRAMES", "64"))
# The ring rig of camera.ring_rig sees a person anywhere within about this distance (m) of its
# centre; sequences that wander farther get a proportionally wider ring.
RING_REACH = 1.5


@dataclasses.dataclass(frozen=True)
class Chunk:
    """Frames ``frames`` (mocap frame indices, 0-based) of ``sequence`` under ``config``."""

    config: ExperimentConfig
    sequence: str
    frames: tuple[int, ...]

    @property
    def key(self) -> str:
        return f"{self.frames[0]:06d}"


# ------------------------------------------------------------------------------------------------
# Sequences, rigs and templates


@functools.lru_cache(maxsize=4)
def load_sequence(source: str, sequence: str, cmu_dir: str | None, builtin_seconds: float):
    """(skeleton, positions (F, P, 3), names) of a sequence; cached per process."""
    from jaxskel import builtin, mocap

    if source == "builtin":
        skeleton = builtin.builtin_skeleton()
        motion = builtin.builtin_motion(seconds=builtin_seconds)
    else:
        skeleton, motion = mocap.load_cmu_trial(resolve_cmu_dir(cmu_dir), sequence)
    positions, names = mocap.forward_kinematics(skeleton, motion)
    positions.setflags(write=False)
    return skeleton, positions, names


def resolve_cmu_dir(cmu_dir: str | None) -> Path:
    path = Path(cmu_dir) if cmu_dir else datasets.cmu_dir()
    if not path.is_dir():
        raise ConfigError(f"folder not found: {path}", key="data.cmu_dir")
    return path


def sequence_names(config: ExperimentConfig) -> tuple[str, ...]:
    if config.data.source == "builtin":
        return ("builtin",)
    if not config.data.sequences:
        raise ConfigError("expected at least one sequence for source 'cmu'", key="data.sequences")
    return config.data.sequences


def evaluated_frames(config: ExperimentConfig, n_frames: int) -> tuple[int, ...]:
    if config.data.frame_step < 1:
        raise ConfigError(f"expected an integer >= 1, got {config.data.frame_step}", key="data.frame_step")
    frames = tuple(range(0, n_frames, config.data.frame_step))
    if config.data.max_frames is not None:
        frames = frames[: config.data.max_frames]
    return frames


def sequence_rig(config: ExperimentConfig, positions: np.ndarray):
    """The sequence's fixed rig: a rig file, or a ring centred on the middle of the root's path."""
    from jaxskel import calib, camera

    rc = config.rig
    if rc.file is not None:
        if not Path(rc.file).is_file():
            raise ConfigError(f"rig file not found: {rc.file}", key="rig.file")
        return calib.load_rig(rc.file).subset(rc.n_cameras) if rc.n_cameras else calib.load_rig(rc.file)
    root_xy = positions[:, 0, :2]
    center = (root_xy.min(0) + root_xy.max(0)) / 2
    reach = float(np.max(np.linalg.norm(root_xy - center, axis=1))) if len(root_xy) else 0.0
    radius = rc.radius if rc.radius is not None else camera.RING_RADIUS * max(1.0, (reach + RING_REACH) / (2 * RING_REACH))
    kwargs = dict(n_cameras=rc.n_cameras, radius=radius, width=rc.width, height=rc.height, center_xy=tuple(center))
    target = (float(center[0]), float(center[1]), camera.RING_TARGET[2])
    if rc.heights is not None:
        kwargs["heights"] = rc.heights
    if rc.fov_deg is not None:
        kwargs["fov_deg"] = rc.fov_deg
    return camera.ring_rig(target=target, **kwargs)


def pipeline_options(config: ExperimentConfig):
    """The pipeline's options from a config's stage sections (validated against each stage's dataclass)."""
    from jaxskel import pipeline

    return pipeline.options_from_sections(
        grid_shape=config.grid.shape, voxel_size=config.grid.voxel_size, fallback_grid_shape=config.grid.fallback_shape,
        carve=config.carve, scoop=config.scoop, prune=config.prune, match=config.match, fit=config.fit,
        elbows=config.elbows,
    )


_ESTIMATORS: dict = {}


def _estimator(config: ExperimentConfig, sequence: str):
    """One compiled estimator per (config, sequence) in each process: a sequence compiles once."""
    # What the estimator is built from: the motion, the rig and the pipeline's options (all hashable).
    data = config.data
    key = (data.source, data.cmu_dir, data.builtin_seconds, sequence, config.rig, pipeline_options(config))
    if key not in _ESTIMATORS:
        from jaxskel import pipeline, skeleton

        skel, positions, names = load_sequence(config.data.source, sequence, config.data.cmu_dir, config.data.builtin_seconds)
        rig = sequence_rig(config, positions)
        template = skeleton.template_from_asf(skel)
        _ESTIMATORS.clear()  # one sequence at a time per worker keeps memory flat
        _ESTIMATORS[key] = (pipeline.PoseEstimator(rig, template, pipeline_options(config)), rig, positions, names)
    return _ESTIMATORS[key]


# ------------------------------------------------------------------------------------------------
# One chunk


def process_chunk(chunk: Chunk) -> dict:
    """Render, estimate and score the frames of one chunk. A failing frame is recorded, never raised."""
    from jaxskel import noise, render, skeleton

    estimator, rig, positions, names = _estimator(chunk.config, chunk.sequence)
    truth_all = skeleton.cmu_joints(positions, names)
    n = len(chunk.frames)
    estimate = np.full((n, len(JOINTS), 3), np.nan)
    times = np.full((n, len(STAGES)), np.nan)
    status, messages, grids = [], [], []
    for k, frame in enumerate(chunk.frames):
        messages.append("")
        grids.append("")
        try:
            silhouettes = render.render_silhouettes(rig, positions[frame], names)
            silhouettes = noise.corrupt_silhouettes(silhouettes, chunk.config.noise, rig, positions[frame], names,
                                                    key=(chunk.sequence, frame))
            result = estimator(silhouettes)
            status.append(result.status)
            if result.grid is not None:  # the fallback grid's shape where the first grid cut the hull
                grids[-1] = "x".join(str(side) for side in result.grid.shape)
            if result.joints is not None:
                estimate[k] = result.joints
            times[k] = [result.times_ms.get(s, np.nan) for s in STAGES]
        except Exception as err:  # noqa: BLE001 - a batch records the failed frame and goes on
            status.append(f"error:{type(err).__name__}")
            messages[-1] = f"{type(err).__name__}: {err}"
    return {
        "sequence": chunk.sequence,
        "frames": np.asarray(chunk.frames, dtype=np.int64),
        "status": np.asarray(status, dtype=str),
        "estimate": estimate,
        "truth": truth_all[list(chunk.frames)],
        "times_ms": times,
        "messages": np.asarray(messages, dtype=str),
        "grid": np.asarray(grids, dtype=str),
    }


# ------------------------------------------------------------------------------------------------
# Files


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_chunk(path: Path, result: dict) -> None:
    buffer = io.BytesIO()
    np.savez(buffer, **{k: v for k, v in result.items() if k != "sequence"})
    _atomic_write_bytes(path, buffer.getvalue())


def load_chunk(path: Path) -> dict:
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


FRAME_COLUMNS = (
    ["sequence", "frame", "status", "ok", "grid"]
    + [f"err_{j}" for j in JOINTS]
    + [f"{kind}_{j}_{a}" for kind in ("est", "gt") for j in JOINTS for a in "xyz"]
    + [f"ms_{s}" for s in STAGES]
    + ["message"]
)


def frames_table(sequence: str, parts: list[dict]) -> list[dict]:
    """Per-frame rows (sorted by frame) from chunk results."""
    rows = []
    for part in sorted(parts, key=lambda p: int(p["frames"][0])):
        errors = 1000.0 * np.linalg.norm(part["estimate"] - part["truth"], axis=-1)
        for k, frame in enumerate(part["frames"]):
            ok = bool(np.all(np.isfinite(part["estimate"][k])))
            row = {"sequence": sequence, "frame": int(frame), "status": str(part["status"][k]), "ok": int(ok),
                   "grid": str(part["grid"][k]) if "grid" in part else ""}
            for j, joint in enumerate(JOINTS):
                row[f"err_{joint}"] = float(errors[k, j])
                for a, axis in enumerate("xyz"):
                    row[f"est_{joint}_{axis}"] = float(part["estimate"][k, j, a])
                    row[f"gt_{joint}_{axis}"] = float(part["truth"][k, j, a])
            for s, stage in enumerate(STAGES):
                row[f"ms_{stage}"] = float(part["times_ms"][k, s])
            row["message"] = str(part["messages"][k]) if "messages" in part else ""
            rows.append(row)
    return rows


def write_frames_csv(path: Path, rows: list[dict]) -> None:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=FRAME_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()})
    _atomic_write_bytes(path, buffer.getvalue().encode())


def read_frames_csv(path: Path) -> dict:
    """Arrays of a per-frame table: frames, status, ok, errors_mm (F, J), times_ms (F, stages)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return {
        "frames": np.array([int(r["frame"]) for r in rows], dtype=np.int64),
        "status": [r["status"] for r in rows],
        "ok": np.array([r["ok"] == "1" for r in rows], dtype=bool),
        "errors_mm": np.array([[float(r[f"err_{j}"]) for j in JOINTS] for r in rows]).reshape(-1, len(JOINTS)),
        "times_ms": np.array([[float(r[f"ms_{s}"]) for s in STAGES] for r in rows]).reshape(-1, len(STAGES)),
        "messages": [r.get("message", "") for r in rows],
        "grid": [r.get("grid", "") for r in rows],
    }


# ------------------------------------------------------------------------------------------------
# Running


def plan(config: ExperimentConfig, chunk_frames: int = DEFAULT_CHUNK_FRAMES) -> dict[str, list[Chunk]]:
    """Chunks of every sequence of the run."""
    chunks = {}
    for sequence in sequence_names(config):
        _, positions, _ = load_sequence(config.data.source, sequence, config.data.cmu_dir, config.data.builtin_seconds)
        frames = evaluated_frames(config, positions.shape[0])
        chunks[sequence] = [Chunk(config, sequence, frames[i:i + chunk_frames]) for i in range(0, len(frames), chunk_frames)]
    return chunks


def _executor(workers: int | None, scheduler: str | None):
    """(submit-many function, close function) for local processes or a Dask cluster."""
    if scheduler:
        from distributed import Client, LocalCluster, as_completed

        if scheduler == "local":
            cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1, processes=True,
                                   dashboard_address=None)
            client = Client(cluster)
        else:
            cluster, client = None, Client(scheduler)

        def run_many(fn, items):
            futures = client.map(fn, items, pure=False)
            for future in as_completed(futures):
                yield future.result()

        def close():
            client.close()
            if cluster is not None:
                cluster.close()

        return run_many, close
    workers = workers or os.cpu_count() or 1
    if workers == 1:
        return (lambda fn, items: (fn(item) for item in items)), (lambda: None)
    import concurrent.futures
    import multiprocessing

    # spawn, not fork: JAX's runtime is multithreaded and does not survive a fork.
    context = multiprocessing.get_context("spawn")
    pool = concurrent.futures.ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_worker_init,
                                                  initargs=(context.Value("i", 0),))

    def run_many(fn, items):
        futures = [pool.submit(fn, item) for item in items]
        for future in concurrent.futures.as_completed(futures):
            yield future.result()

    return run_many, (lambda: pool.shutdown(cancel_futures=True))


def _worker_init(counter):
    """Each worker on a CPU of its own, taken in turn: JAX then computes with one thread per
    worker, and the workers do not contend for the cores (:mod:`jaxskel.threads`)."""
    from jaxskel import threads

    with counter.get_lock():
        index = counter.value
        counter.value += 1
    threads.pin_to_cpu(index)


def _save_result(out: Path, result: dict) -> str:
    seq = str(result["sequence"])
    save_chunk(out / "chunks" / seq / f"{int(result['frames'][0]):06d}.npz", result)
    return seq


def run_batch(config: ExperimentConfig, out: Path, workers: int | None = None, scheduler: str | None = None,
              progress: bool = True, chunk_frames: int = DEFAULT_CHUNK_FRAMES,
              on_chunk: Callable[[str], None] | None = None) -> dict[str, dict]:
    """Evaluate every sequence of ``config`` into ``out``, resuming; returns each sequence's frame arrays."""
    out = Path(out)
    chunks = plan(config, chunk_frames)
    todo = []
    for sequence, items in chunks.items():
        if (out / "frames" / f"{sequence}.csv").is_file():
            continue
        todo += [c for c in items if not (out / "chunks" / sequence / f"{c.key}.npz").is_file()]
    bar = None
    if progress and todo:
        from tqdm import tqdm

        bar = tqdm(total=sum(len(c.frames) for c in todo), unit="frame", desc=config.name)
    if todo:
        run_many, close = _executor(workers, scheduler)
        try:
            for result in run_many(process_chunk, todo):
                seq = _save_result(out, result)
                if bar is not None:
                    bar.update(len(result["frames"]))
                if on_chunk is not None:
                    on_chunk(seq)
                _finish_sequence_if_complete(out, seq, chunks[seq])
        finally:
            close()
            if bar is not None:
                bar.close()
    for sequence, items in chunks.items():
        _finish_sequence_if_complete(out, sequence, items)
    missing = [s for s in chunks if not (out / "frames" / f"{s}.csv").is_file()]
    if missing:
        raise InputError(f"run {out}: sequences {missing} did not finish")
    return {s: read_frames_csv(out / "frames" / f"{s}.csv") for s in chunks}


def _finish_sequence_if_complete(out: Path, sequence: str, items: Iterable[Chunk]) -> None:
    target = out / "frames" / f"{sequence}.csv"
    if target.is_file():
        return
    paths = [out / "chunks" / sequence / f"{c.key}.npz" for c in items]
    if all(p.is_file() for p in paths):
        write_frames_csv(target, frames_table(sequence, [load_chunk(p) for p in paths]))


def median_timing(per_sequence: dict[str, dict]) -> dict[str, float]:
    times = np.concatenate([s["times_ms"] for s in per_sequence.values()]) if per_sequence else np.zeros((0, len(STAGES)))
    return {stage: (float(np.nanmedian(times[:, k])) if np.isfinite(times[:, k]).any() else math.nan)
            for k, stage in enumerate(STAGES)}
