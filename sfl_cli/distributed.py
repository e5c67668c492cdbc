"""Multi-host training with `jax.distributed`: every host runs the same `sfl train` command, the seeds (or
each seed's env batch) spread over all hosts' devices, and host 0 alone writes the run directory."""

from __future__ import annotations

import os
import sys

import jax
import numpy as np

from sfl_cli.errors import SflError


def initialize() -> None:
    """Join the run. On SLURM, Open MPI, Kubernetes or Cloud TPU jax finds the coordinator itself;
    elsewhere set JAX_COORDINATOR_ADDRESS=HOST:PORT, SFL_NUM_PROCESSES and SFL_PROCESS_ID on every host."""
    count, index = os.environ.get("SFL_NUM_PROCESSES"), os.environ.get("SFL_PROCESS_ID")
    if (count is None) != (index is None):
        raise SflError("set both SFL_NUM_PROCESSES and SFL_PROCESS_ID (or neither, on a cluster jax detects)")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU hosts (GPUs use NCCL regardless)
    # The CPU collectives library greets on file descriptor 1 when hosts connect; stdout is for data, so
    # descriptor 1 goes to stderr and Python's sys.stdout keeps the real stdout.
    sys.stdout.flush()
    sys.stdout = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)
    try:
        if count is None:
            jax.distributed.initialize()
        else:
            jax.distributed.initialize(num_processes=int(count), process_id=int(index))
    except (ValueError, RuntimeError) as error:
        raise SflError(f"cannot join the distributed run: {str(error).splitlines()[0]}")


def is_writer() -> bool:
    """Host 0 writes files and prints results; the other hosts only compute."""
    return jax.process_index() == 0


def to_host(tree):
    """Numpy copies of (possibly multi-host) arrays; with several hosts every host must call this."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))


def agree(flag: bool) -> bool:
    """Host 0's value of a host-side decision (the time budget), so that every host stops at one update."""
    if jax.process_count() == 1:
        return flag
    from jax.experimental import multihost_utils

    return bool(multihost_utils.broadcast_one_to_all(np.asarray(flag)))


def any_host(flag: bool) -> bool:
    """Whether any host's flag is set (a signal that reached some hosts only), agreed by every host."""
    if jax.process_count() == 1:
        return flag
    from jax.experimental import multihost_utils

    return bool(np.any(multihost_utils.process_allgather(np.asarray([flag]))))
