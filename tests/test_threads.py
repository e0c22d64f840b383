"""jaxskel.threads: the process's CPUs, which size JAX's CPU thread pool, and the batch workers' pinning."""

import os
import subprocess
import sys
import time

import jax.numpy as jnp
import pytest

from jaxskel import batch, threads
from jaxskel.errors import InputError

linux_only = pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="CPU affinity is Linux-only")


@pytest.mark.parametrize("n", [0, -1, True])
def test_limit_cpus_refuses_a_bad_count(n):
    with pytest.raises(InputError, match="whole number of CPUs"):
        threads.limit_cpus(n)


@linux_only
def test_limit_cpus_refuses_once_jax_computes():
    jnp.zeros(1).block_until_ready()  # JAX's CPU backend is running in this process from here on
    with pytest.raises(InputError, match="already started"):
        threads.limit_cpus(1)
    with pytest.raises(InputError, match="already started"):
        threads.pin_to_cpu(0)


@linux_only
def test_limit_cpus_in_a_fresh_process():
    """Before JAX starts, the process is restricted to the first CPU of its own set, and JAX then
    computes on it; the command line's --cpus does the same."""
    first = min(os.sched_getaffinity(0))
    code = (
        "import os; from jaxskel import threads; import jax.numpy as jnp; "
        "print(threads.limit_cpus(1), sorted(os.sched_getaffinity(0)), float(jnp.arange(4.0).sum()))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split("\n")[0]
    assert out == f"({first},) [{first}] 6.0"
    refused = subprocess.run(
        [sys.executable, "-m", "jaxskel.cli", "--cpus", "0", "bench"], capture_output=True, text=True
    )
    assert refused.returncode == 2 and "whole number of CPUs" in refused.stderr


def _affinity(_):
    time.sleep(1.0)  # long enough that both workers take tasks, not the first alone
    return os.getpid(), sorted(os.sched_getaffinity(0))


@linux_only
def test_batch_workers_take_a_cpu_each():
    """Local batch workers are pinned in turn to the CPUs of the parent: one each, distinct while
    there are as many CPUs as workers."""
    cpus = threads.available_cpus()
    run_many, close = batch._executor(2, None)
    try:
        got = dict(run_many(_affinity, range(6)))  # worker pid -> its CPUs
    finally:
        close()
    assert len(got) == 2, got
    assert all(len(a) == 1 and a[0] in cpus for a in got.values()), got
    if len(cpus) >= 2:
        assert len({a[0] for a in got.values()}) == 2, got
