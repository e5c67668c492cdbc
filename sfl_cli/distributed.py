"""Multi-host training with `jax.distributed`: every host runs the same `sfl train` command, the seeds (or
each seed's env batch) spread over all hosts' devices, and host 0 alone writes the run directory. How a
run's seeds and env batches are laid out over the visible devices (one host or several) is here too."""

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


# --- the layout of a run over the visible devices ---------------------------------------------------------
def _mesh(axis: str):
    return jax.sharding.Mesh(np.array(jax.devices()), (axis,))


def shard_seeds(states):
    """Spread the seed axis over every visible device (jit then runs each device's seeds there), when
    the seeds divide evenly; otherwise leave the states where they are (see `env_batch_sharding`)."""
    devices = jax.devices()
    seeds = jax.tree.leaves(states)[0].shape[0]
    if len(devices) == 1 or seeds % len(devices):
        return states
    return jax.device_put(states, jax.sharding.NamedSharding(_mesh("seeds"), jax.sharding.PartitionSpec("seeds")))


def env_batch_sharding(config: dict):
    """When the seeds do not divide over the visible devices (one seed on two GPUs, say), each seed's
    environment batch is split across them instead: the levels of every update carry this sharding
    constraint and XLA partitions the rollout and the PPO step along the env axis (gradients all-reduced).
    None when there is one device, the seeds divide, or the batch does not."""
    devices = len(jax.devices())
    if devices == 1 or config["seeds"] % devices == 0 or config["ppo"]["num_envs"] % devices:
        return None
    return jax.sharding.NamedSharding(_mesh("envs"), jax.sharding.PartitionSpec("envs"))


def sharding_mode(config: dict) -> str:
    """What spreads over the devices: "seeds", "envs" (see above) or "none"."""
    devices = len(jax.devices())
    if devices > 1 and config["seeds"] % devices == 0:
        return "seeds"
    return "none" if env_batch_sharding(config) is None else "envs"


def constrain(levels, sharding):
    return levels if sharding is None else jax.lax.with_sharding_constraint(levels, sharding)
