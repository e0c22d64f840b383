"""Batch evaluation of CMU (or built-in) sequences: chunks of frames run anywhere, results kept on disk.

A run is split into chunks of consecutive evaluated frames (:data:`DEFAULT_CHUNK_FRAMES`, 16).
Each chunk renders its frames from the sequence's rig, runs the estimator and scores it against the
mocap joints; its results are written atomically to ``<out>/chunks/<sequence>/<first frame>.npz``
as soon as it finishes. When every evaluated frame of a sequence is on disk, the sequence's
per-frame table ``<out>/frames/<sequence>.csv`` is written (atomically too).

A run that is interrupted and started again reuses every frame already on disk (whatever chunks
held them) and evaluates only the rest, so a kill loses at most one chunk per worker; it says how
many frames it reused, and its final metrics equal an uninterrupted run's (each frame's estimate
depends on that frame alone).

Chunks run in local worker processes (the default), or on a Dask cluster. The progress bar counts
frames as workers finish them (on Dask, as chunks finish) and shows tqdm's rate and ETA.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import io
import math
import os
import queue
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from jaxskel import datasets
from jaxskel.config import ExperimentConfig
from jaxskel.errors import ConfigError, InputError
from jaxskel.skeleton import JOINTS

STAGES = ("carve", "scoop", "match", "fit", "total")
# Frames per chunk: the unit of work and of what a kill can lose. JAXSKEL_CHUNK_FRAMES overrides it (tests).
DEFAULT_CHUNK_FRAMES = int(os.environ.get("JAXSKEL_CHUNK_FRAMES", "16"))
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
    radius = (
        rc.radius if rc.radius is not None else camera.RING_RADIUS * max(1.0, (reach + RING_REACH) / (2 * RING_REACH))
    )
    kwargs: dict[str, Any] = dict(
        n_cameras=rc.n_cameras, radius=radius, width=rc.width, height=rc.height, center_xy=tuple(center)
    )
    target = (float(center[0]), float(center[1]), camera.RING_TARGET[2])
    if rc.heights is not None:
        kwargs["heights"] = rc.heights
    if rc.fov_deg is not None:
        kwargs["fov_deg"] = rc.fov_deg
    return camera.ring_rig(target=target, **kwargs)


def pipeline_options(config: ExperimentConfig):
    """The pipeline's options of a config: its grid and its stage sections (already typed and checked)."""
    from jaxskel import pipeline
    from jaxskel.config import STAGE_SECTIONS

    return pipeline.PipelineOptions(
        grid_shape=config.grid.shape,
        voxel_size=config.grid.voxel_size,
        fallback_grid_shape=config.grid.fallback_shape,
        **{name: getattr(config, name) for name in STAGE_SECTIONS},
    )


def _estimator(config: ExperimentConfig, sequence: str):
    """(estimator, rig, positions, names) of a sequence under ``config``: one compiled estimator per
    process for the sequence it is working on (a sequence compiles once)."""
    data = config.data
    return _sequence_estimator(
        data.source, data.cmu_dir, data.builtin_seconds, sequence, config.rig, pipeline_options(config)
    )


@functools.lru_cache(maxsize=1)  # one sequence at a time per worker keeps memory flat
def _sequence_estimator(source, cmu_dir, builtin_seconds, sequence, rig_config, options):
    from jaxskel import pipeline, skeleton

    skel, positions, names = load_sequence(source, sequence, cmu_dir, builtin_seconds)
    rig = sequence_rig(ExperimentConfig(rig=rig_config), positions)
    return pipeline.PoseEstimator(rig, skeleton.template_from_asf(skel), options), rig, positions, names


# ------------------------------------------------------------------------------------------------
# One chunk


# Where process_chunk reports each finished frame as (sequence, frame): a callable in the process
# that runs the batch, a queue in a worker process (set by _worker_init), or None.
_FRAME_SINK = None


def _frame_done(sequence: str, frame: int) -> None:
    sink = _FRAME_SINK
    if sink is None:
        return
    if callable(sink):
        sink((sequence, frame))
    else:
        sink.put((sequence, frame))


def process_chunk(chunk: Chunk) -> dict:
    """Render, estimate and score the frames of one chunk, reporting each finished frame
    (:func:`_frame_done`). A failing frame is recorded, never raised."""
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
            silhouettes = noise.corrupt_silhouettes(
                silhouettes, chunk.config.noise, rig, positions[frame], names, key=(chunk.sequence, frame)
            )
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
        _frame_done(chunk.sequence, frame)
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


def _saved_frames(path: Path) -> tuple[int, ...]:
    """The frames a chunk file holds; none when it cannot be read (then they are evaluated again)."""
    try:
        with np.load(path) as data:
            return tuple(int(f) for f in data["frames"])
    except (OSError, ValueError, KeyError, EOFError):
        return ()


FRAME_COLUMNS = (
    ["sequence", "frame", "status", "ok", "grid"]
    + [f"err_{j}" for j in JOINTS]
    + [f"{kind}_{j}_{a}" for kind in ("est", "gt") for j in JOINTS for a in "xyz"]
    + [f"ms_{s}" for s in STAGES]
    + ["message"]
)


def frames_table(sequence: str, parts: list[dict], frames: Iterable[int] | None = None) -> list[dict]:
    """Per-frame rows, sorted by frame, from chunk results: of ``frames`` (default: every frame of
    the parts), each taken once."""
    wanted = None if frames is None else set(int(f) for f in frames)
    rows = {}
    for part in parts:
        errors = 1000.0 * np.linalg.norm(part["estimate"] - part["truth"], axis=-1)
        for k, frame in enumerate(part["frames"]):
            if int(frame) in rows or (wanted is not None and int(frame) not in wanted):
                continue
            ok = bool(np.all(np.isfinite(part["estimate"][k])))
            row = {
                "sequence": sequence,
                "frame": int(frame),
                "status": str(part["status"][k]),
                "ok": int(ok),
                "grid": str(part["grid"][k]) if "grid" in part else "",
            }
            for j, joint in enumerate(JOINTS):
                row[f"err_{joint}"] = float(errors[k, j])
                for a, axis in enumerate("xyz"):
                    row[f"est_{joint}_{axis}"] = float(part["estimate"][k, j, a])
                    row[f"gt_{joint}_{axis}"] = float(part["truth"][k, j, a])
            for s, stage in enumerate(STAGES):
                row[f"ms_{stage}"] = float(part["times_ms"][k, s])
            row["message"] = str(part["messages"][k]) if "messages" in part else ""
            rows[int(frame)] = row
    return [rows[f] for f in sorted(rows)]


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


def plan(
    config: ExperimentConfig, chunk_frames: int = DEFAULT_CHUNK_FRAMES, done: dict[str, set[int]] | None = None
) -> dict[str, list[Chunk]]:
    """Chunks of every sequence of the run, of the evaluated frames not in ``done[sequence]``."""
    chunks = {}
    for sequence, frames in evaluated_by_sequence(config).items():
        left = [f for f in frames if f not in (done or {}).get(sequence, ())]
        chunks[sequence] = [
            Chunk(config, sequence, tuple(left[i : i + chunk_frames])) for i in range(0, len(left), chunk_frames)
        ]
    return chunks


def evaluated_by_sequence(config: ExperimentConfig) -> dict[str, tuple[int, ...]]:
    """The evaluated frames of every sequence of the run."""
    out = {}
    for sequence in sequence_names(config):
        _, positions, _ = load_sequence(config.data.source, sequence, config.data.cmu_dir, config.data.builtin_seconds)
        out[sequence] = evaluated_frames(config, positions.shape[0])
    return out


def _executor(workers: int | None, scheduler: str | None):
    """(run-many function, close function) for local processes or a Dask cluster.

    ``run_many(fn, items, on_frame=None)`` yields each item's result as it finishes; ``on_frame``
    receives each frame that :func:`process_chunk` reports finished, as soon as a worker reports it
    (on Dask frames are not reported one by one: the caller counts a chunk's frames with its result).
    """
    if scheduler:
        return _dask_executor(workers, scheduler)
    workers = workers or os.cpu_count() or 1
    if workers == 1:
        return _in_process, (lambda: None)
    import concurrent.futures
    import multiprocessing

    # spawn, not fork: JAX's runtime is multithreaded and does not survive a fork.
    context = multiprocessing.get_context("spawn")
    frames = context.Queue()
    pool = concurrent.futures.ProcessPoolExecutor(
        max_workers=workers, mp_context=context, initializer=_worker_init, initargs=(context.Value("i", 0), frames)
    )

    def run_many(fn, items, on_frame=None):
        pending = {pool.submit(fn, item) for item in items}
        while pending:
            finished, pending = concurrent.futures.wait(
                pending, timeout=0.25, return_when=concurrent.futures.FIRST_COMPLETED
            )
            _drain(frames, on_frame)
            for future in finished:
                yield future.result()

    def close():
        pool.shutdown(cancel_futures=True)
        frames.close()

    return run_many, close


def _in_process(fn, items, on_frame=None):
    global _FRAME_SINK
    for item in items:
        _FRAME_SINK = on_frame
        try:
            result = fn(item)
        finally:
            _FRAME_SINK = None
        yield result


def _drain(frames, on_frame) -> None:
    while True:
        try:
            item = frames.get_nowait()
        except queue.Empty:
            return
        if on_frame is not None:
            on_frame(item)


def _dask_executor(workers: int | None, scheduler: str):
    from distributed import Client, LocalCluster, as_completed

    if scheduler == "local":
        cluster = LocalCluster(
            n_workers=workers or os.cpu_count() or 1, threads_per_worker=1, processes=True, dashboard_address=None
        )
        client = Client(cluster)
    else:
        cluster, client = None, Client(scheduler)

    def run_many(fn, items, on_frame=None):
        futures = client.map(fn, items, pure=False)
        for future in as_completed(futures):
            yield future.result()

    def close():
        client.close()
        if cluster is not None:
            cluster.close()

    return run_many, close


def _worker_init(counter, frames=None):
    """Each worker on a CPU of its own, taken in turn: JAX then computes with one thread per
    worker, and the workers do not contend for the cores (:mod:`jaxskel.threads`). ``frames``: the
    queue its finished frames are reported to."""
    global _FRAME_SINK
    from jaxskel import threads

    _FRAME_SINK = frames
    with counter.get_lock():
        index = counter.value
        counter.value += 1
    threads.pin_to_cpu(index)


def _save_result(out: Path, result: dict) -> str:
    seq = str(result["sequence"])
    save_chunk(out / "chunks" / seq / f"{int(result['frames'][0]):06d}.npz", result)
    return seq


def run_batch(
    config: ExperimentConfig,
    out: Path,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    chunk_frames: int = DEFAULT_CHUNK_FRAMES,
    on_chunk: Callable[[str], None] | None = None,
) -> dict[str, dict]:
    """Evaluate every sequence of ``config`` into ``out``, resuming; returns each sequence's frame arrays.

    With ``progress``: a line saying how many frames an earlier run left on disk (when it left
    any), then a bar counting frames as they finish. ``on_chunk(sequence)`` after each saved chunk.
    """
    out = Path(out)
    evaluated = evaluated_by_sequence(config)
    done = {s: _frames_on_disk(out, s, frames) for s, frames in evaluated.items()}
    chunks = plan(config, chunk_frames, done)
    todo = [c for items in chunks.values() for c in items]
    total, reused = sum(map(len, evaluated.values())), sum(map(len, done.values()))
    if progress and reused:
        print(f"resuming: {reused} of {total} frames already done in {out}", flush=True)
    if todo:
        _run_chunks(
            config,
            out,
            todo,
            evaluated,
            done,
            workers,
            scheduler,
            on_chunk,
            bar=_progress_bar(config, total, reused) if progress else None,
        )
    for sequence, frames in evaluated.items():
        _finish_sequence(out, sequence, frames, done[sequence])
    missing = [s for s in evaluated if not (out / "frames" / f"{s}.csv").is_file()]
    if missing:
        raise InputError(f"run {out}: sequences {missing} did not finish")
    return {s: read_frames_csv(out / "frames" / f"{s}.csv") for s in evaluated}


def _progress_bar(config: ExperimentConfig, total: int, reused: int):
    from tqdm import tqdm

    return tqdm(total=total, initial=reused, unit="frame", desc=config.name)


def _run_chunks(config, out: Path, todo: list[Chunk], evaluated, done, workers, scheduler, on_chunk, bar) -> None:
    """Run ``todo`` and save each chunk as it finishes; the bar counts each frame once, when a worker
    reports it or else with its chunk."""
    counted = set()

    def count(item) -> None:
        if item not in counted:
            counted.add(item)
            if bar is not None:
                bar.update(1)

    run_many, close = _executor(workers, scheduler)
    try:
        for result in run_many(process_chunk, todo, on_frame=count):
            seq = _save_result(out, result)
            for frame in result["frames"]:
                count((seq, int(frame)))
            done[seq].update(int(f) for f in result["frames"])
            if on_chunk is not None:
                on_chunk(seq)
            _finish_sequence(out, seq, evaluated[seq], done[seq])
    finally:
        close()
        if bar is not None:
            bar.close()


def _frames_on_disk(out: Path, sequence: str, frames: tuple[int, ...]) -> set[int]:
    """The evaluated frames of ``sequence`` an earlier run left in ``out``: all of them when its
    table is written, else those of its chunk files."""
    if (out / "frames" / f"{sequence}.csv").is_file():
        return set(frames)
    saved: set[int] = set()
    for path in sorted((out / "chunks" / sequence).glob("*.npz")):
        saved.update(_saved_frames(path))
    return saved & set(frames)


def _finish_sequence(out: Path, sequence: str, frames: tuple[int, ...], done: set[int]) -> None:
    """Write the sequence's per-frame table once every evaluated frame is on disk."""
    target = out / "frames" / f"{sequence}.csv"
    if target.is_file() or not done.issuperset(frames):
        return
    parts = [load_chunk(p) for p in sorted((out / "chunks" / sequence).glob("*.npz")) if _saved_frames(p)]
    write_frames_csv(target, frames_table(sequence, parts, frames))


def median_timing(per_sequence: dict[str, dict]) -> dict[str, float]:
    times = (
        np.concatenate([s["times_ms"] for s in per_sequence.values()]) if per_sequence else np.zeros((0, len(STAGES)))
    )
    return {
        stage: (float(np.nanmedian(times[:, k])) if np.isfinite(times[:, k]).any() else math.nan)
        for k, stage in enumerate(STAGES)
    }
