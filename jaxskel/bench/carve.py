"""Speed of space carving at the paper's settings: 10 cameras, 640 x 480, a 96 x 96 x 128 grid of 15 mm.

Input: silhouettes of the built-in procedural walk (no data needed) rendered from the default ring
rig, the same frames for every peer. Reported (medians after compilation, many repetitions):

- ``jaxskel_ms``: one frame through :func:`jaxskel.carve.carve_frame` -- grid placement from the
  silhouettes, the carve, the occupancy back as NumPy -- from NumPy silhouettes;
- ``batched_ms``: per frame, ``F`` frames at once through :func:`jaxskel.carve.carve_batch`;
- ``numpy_ms``: the peer, :func:`jaxskel.carve.carve_hull_tables`: the same rule in NumPy with
  every voxel's pixel per camera precomputed once for the rig (``numpy_tables_s`` to build,
  ``numpy_tables_mb`` held), then per frame one gather and one AND per camera, on the grid
  ``carve_frame`` chose (its voxels are checked equal to ours); the tests check it against
  :func:`jaxskel.carve.carve_hull_numpy`, which projects every voxel every frame;
- ``hull_ms``: :meth:`Carver.hull` on a fixed grid with the silhouettes already on the device;
  ``dense_ms``: the fallback that tests every voxel; ``*_cpu_ms``: CPU time of this process (less
  disturbed than wall time when other jobs share the machine; XLA may use several threads).

    jaxskel bench --stages carve    (or python -m jaxskel.bench.carve [--quick] [--out FILE])
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import numpy as np

from jaxskel import carve, render
from jaxskel.bench.timing import machine, median_ms, write_json
from jaxskel.builtin import builtin_motion, builtin_skeleton
from jaxskel.camera import ring_rig
from jaxskel.mocap import forward_kinematics

# Frames carved per round (and the batch size of carve_batch).
BATCH = 8


def _frames(n_frames: int):
    """The ring rig and ``n_frames`` silhouettes of the built-in walk spread over 2 s."""
    rig = ring_rig()
    positions, names = forward_kinematics(builtin_skeleton(), builtin_motion(seconds=2.0, fps=30.0))
    return rig, [render.render_silhouettes(rig, p, names) for p in positions[:: len(positions) // n_frames][:n_frames]]


def _single_and_batched(frames, carver, rounds: int) -> dict:
    """Median wall and CPU ms per frame of carve_frame and carve_batch. Rounds alternate a pass of
    single frames with a few batches, so that both see the same load on a shared machine while each
    runs in its steady state (a batch right after single frames runs with its kernels and buffers cold)."""
    batch = np.stack(frames)
    times: dict[str, list[float]] = {"single": [], "single_cpu": [], "batched": [], "batched_cpu": []}
    for _ in range(rounds):
        for f in frames:
            wall, cpu = time.perf_counter(), time.process_time()
            carve.carve_frame(f, carver)
            times["single"].append(time.perf_counter() - wall)
            times["single_cpu"].append(time.process_time() - cpu)
        for _ in range(3):
            wall, cpu = time.perf_counter(), time.process_time()
            carve.carve_batch(batch, carver)
            times["batched"].append((time.perf_counter() - wall) / len(batch))
            times["batched_cpu"].append((time.process_time() - cpu) / len(batch))
    return {k: 1e3 * statistics.median(v) for k, v in times.items()} | {
        "samples": {k: len(times[k]) for k in ("single", "batched")}
    }


def _fixed_grid(frames, carver, origin, repeats: int) -> dict:
    """Carver.hull on a fixed grid (silhouettes on the device) and the dense fallback, ms."""
    on_device = [jax.device_put(f) for f in frames]
    jax.block_until_ready(carver.hull(on_device[0], origin))
    hull_ms = median_ms(lambda f: jax.block_until_ready(carver.hull(f, origin)), on_device, repeats)
    dense = carver._kernels["single"]
    vs, mv = carver._scalars
    origin_device = jax.numpy.asarray(origin, jax.numpy.float32)

    def dense_carve(f):
        occupied, flat, _ = dense["dense"](f, carver.cams, origin_device, vs, mv)
        return jax.block_until_ready(dense["write"](occupied, flat))

    dense_carve(on_device[0])
    return {"hull_ms": hull_ms, "dense_ms": median_ms(dense_carve, on_device, max(3, repeats // 4))}


def _numpy_peer(frames, rig, carver, results, repeats: int) -> dict:
    """The NumPy peer with tables built once for the rig: ms per frame, build time, size; every
    frame's voxels checked against carve_frame's."""
    start = time.perf_counter()
    tables = carve.pixel_tables(rig, carve.placement_lattice(carver))
    build_s = time.perf_counter() - start
    for f, result in zip(frames, results, strict=True):
        peer = carve.carve_hull_tables(f, tables, result.grid, min_views=carver.min_views)
        differ = int((peer != result.occupancy).sum())
        assert differ <= 1e-3 * peer.size, f"carve_frame and the NumPy peer differ in {differ} voxels"
    pairs = list(zip(frames, (r.grid for r in results), strict=True))
    ms = median_ms(
        lambda pair: carve.carve_hull_tables(pair[0], tables, pair[1], min_views=carver.min_views),
        pairs,
        max(len(pairs), repeats // 4),
    )
    return {
        "numpy_ms": ms,
        "numpy_tables_s": build_s,
        "numpy_tables_mb": tables.nbytes / 1e6,
        "numpy_lattice": list(tables.lattice.shape),
    }


def run(quick: bool = False) -> dict:
    """Benchmark entry: ``{"jaxskel_ms", "batched_ms", "numpy_ms", "device", "cameras", "grid", ...}``."""
    rig, frames = _frames(4 if quick else BATCH)
    carver = carve.make_carver(rig)
    repeats = 10 if quick else 40
    results = [carve.carve_frame(f, carver) for f in frames]  # compiles
    carve.carve_batch(np.stack(frames), carver)
    timed = _single_and_batched(frames, carver, max(2, repeats // 4))
    fixed = _fixed_grid(frames, carver, results[0].grid.origin, repeats)
    peer = _numpy_peer(frames, rig, carver, results, repeats)
    H, W = rig.image_shape
    return {
        "stage": "carve",
        "jaxskel_ms": timed["single"],
        "batched_ms": timed["batched"],
        **peer,
        **fixed,
        "jaxskel_cpu_ms": timed["single_cpu"],
        "batched_cpu_ms": timed["batched_cpu"],
        "device": jax.default_backend(),
        "device_name": str(jax.devices()[0]),
        "cameras": len(rig),
        "grid": list(carver.grid_shape),
        "voxel_size_m": carver.voxel_size,
        "resolution": [W, H],
        "frames": len(frames),
        "batch": len(frames),
        "repeats": repeats,
        "samples": timed["samples"],
        "occupied_voxels_median": int(statistics.median(r.n_occupied for r in results)),
        "statuses": sorted({r.status for r in results}),
        "overflow_frames": int(sum(r.overflow for r in results)),
        "capacities": {"blocks_8": carver.block_capacity, "sub_blocks_4": carver.sub_capacity},
        "fast_path": "coarse-to-fine block tests (pooled summed-area tables) -> 4^3 candidate blocks, staged jits",
        "machine": machine(),
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames and repetitions")
    parser.add_argument("--out", help="write the JSON entry here")
    args = parser.parse_args(argv)
    r = run(quick=args.quick)
    print(
        f"carve on {r['device']} ({r['device_name']}): {r['cameras']} cameras at {r['resolution'][0]}x{r['resolution'][1]}, "
        f"grid {'x'.join(map(str, r['grid']))}, {r['frames']} frames, {r['samples']['single']} single / {r['samples']['batched']} batched runs (medians)"
    )
    for key, label in (
        ("jaxskel_ms", "carve_frame (placement + carve)"),
        ("batched_ms", f"carve_batch, per frame (F={r['batch']})"),
        ("numpy_ms", "NumPy peer (precomputed pixel tables)"),
        ("hull_ms", "Carver.hull (fixed grid, on device)"),
        ("dense_ms", "dense fallback (every voxel)"),
        ("jaxskel_cpu_ms", "carve_frame, process CPU time"),
        ("batched_cpu_ms", "carve_batch, process CPU time / frame"),
    ):
        print(f"  {label:40s} {r[key]:9.2f} ms")
    write_json(args.out, r)


if __name__ == "__main__":
    main()
