"""How many CPU threads JAX computes with: pin the process to some of its CPUs before JAX starts.

XLA's CPU backend splits a kernel above a certain size across its intra-op thread pool, one thread
per CPU the process may run on. On the pipeline's small arrays (a 64-node graph, a 5 x 12 DTW
batch, a 15-joint fit) handing the pieces to other threads costs more than the work: on a 2-core
machine one frame's labelling takes about 0.41 ms on one thread against 0.77 ms on two, while
carving's large kernels gain from the second thread (see the README's *Runtime*). JAX sizes the
pool from the process's CPU affinity when its CPU backend starts and offers no other control
(jax-ml/jax#1539), so :func:`limit_cpus` must run before the first JAX computation.

Batch workers (:func:`jaxskel.batch.run_batch`) each take one CPU this way: the processes are
the parallelism, and two-thread pools in two processes on two cores only contend. The workers
take the parent's CPUs in order, so two runs side by side should be given CPUs of their own
(``taskset -c 0-7 jaxskel run ...`` and ``taskset -c 8-15 jaxskel run ...``), or both would pin
their workers to the same first CPUs.
"""

from __future__ import annotations

import os

from jaxskel.errors import InputError


def available_cpus() -> tuple[int, ...]:
    """The CPUs this process may run on (all of ``os.cpu_count()`` where affinity is unknown)."""
    if hasattr(os, "sched_getaffinity"):
        return tuple(sorted(os.sched_getaffinity(0)))
    return tuple(range(os.cpu_count() or 1))


def _check_backend_not_started(what: str) -> None:
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        raise InputError(
            f"{what}: JAX's CPU backend has already started, and its thread pool keeps the size it "
            "started with; call this before the first JAX computation (e.g. at the top of the script)"
        )


def limit_cpus(n: int) -> tuple[int, ...]:
    """Run this process, and so JAX's CPU thread pool, on ``n`` of its CPUs (the first ``n`` of
    :func:`available_cpus`); returns them. Linux only (``os.sched_setaffinity``); raises
    ``InputError`` where it is missing, for ``n`` < 1, or once JAX has started computing."""
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise InputError(f"limit_cpus: n must be a whole number of CPUs >= 1, got {n!r}")
    if not hasattr(os, "sched_setaffinity"):
        raise InputError(
            "limit_cpus: this platform cannot restrict a process's CPUs (os.sched_setaffinity is "
            "Linux-only); run without a CPU limit"
        )
    _check_backend_not_started("limit_cpus")
    cpus = available_cpus()[: int(n)]
    os.sched_setaffinity(0, cpus)
    return cpus


def pin_to_cpu(index: int) -> int | None:
    """Pin this process to the ``index``-th of its CPUs (wrapping around); returns the CPU, or None
    where the platform cannot pin (the process then shares all CPUs, as without it)."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    _check_backend_not_started("pin_to_cpu")
    cpus = available_cpus()
    cpu = cpus[int(index) % len(cpus)]
    os.sched_setaffinity(0, (cpu,))
    return cpu
