"""The recurrent layers, forward + backward over a minibatch's sequences: flax's cell stepped by
`nn.scan` (the layer as it was; the reference in tests/test_agents.py) against `networks.LSTM` /
`networks.GRU` (the input projection of every step in one matmul before the scan, and a hand-written
backward pass that takes the recurrent kernel's gradient in one matmul after the reverse scan), in
the same run, interleaved.

    python benchmarks/bench_recurrent.py [--repeats 5] [--min-time 0.3]

Shapes (steps × actors per PPO minibatch, the layer's input and size) are those of the presets' networks
on this machine's configurations: Minigrid paper (LSTM 256 on the 149-wide conv ⊕ direction embedding,
32 envs × 256 steps in 4 minibatches), Minigrid cpu (LSTM 64, 32 × 128), JaxNav cpu (GRU 64 on a
64-wide embedding, 32 × 256) and JaxNav paper scaled to 32 × 64 (GRU 512). Each time is the best of
`repeats` timings of at least `min-time` seconds of the jitted gradient of a scalar of the outputs.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp

from sfl_cli.agents.networks import GRU, LSTM

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from test_agents import _FlaxCellOverTime, _Ours  # noqa: E402

SHAPES = [  # label, ours, flax cell, steps, actors, inputs, features
    ("minigrid paper", LSTM, nn.OptimizedLSTMCell, 256, 8, 149, 256),
    ("minigrid cpu", LSTM, nn.OptimizedLSTMCell, 128, 8, 149, 64),
    ("jaxnav cpu", GRU, nn.GRUCell, 256, 8, 64, 64),
    ("jaxnav paper/8", GRU, nn.GRUCell, 64, 8, 512, 512),
]


def gradient_fn(module, carry, inputs, resets):
    def loss(params, inputs):
        _, outputs = module.apply(params, carry, inputs, resets)
        return jnp.sum(outputs ** 2)

    return jax.jit(jax.grad(loss, (0, 1)))


def rate(fn, args, min_time: float) -> float:
    """Seconds per call, over at least `min_time` seconds."""
    jax.block_until_ready(fn(*args))
    calls, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < min_time or calls == 0:
        jax.block_until_ready(fn(*args))
        calls += 1
    return elapsed / calls


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--min-time", type=float, default=0.3)
    args = parser.parse_args(argv)
    print(f"{'shape':<16} {'layer':<9} {'T x B':>8} {'flax ms':>8} {'ours ms':>8} {'ratio':>6}")
    for label, layer, cell, steps, actors, inputs_size, features in SHAPES:
        keys = jax.random.split(jax.random.PRNGKey(0), 3)
        inputs = jax.random.normal(keys[0], (steps, actors, inputs_size))
        resets = jax.random.bernoulli(keys[1], 0.01, (steps, actors))
        carry = jnp.zeros((actors, features))
        carry = (carry, carry) if layer is LSTM else carry
        reference = _FlaxCellOverTime(cell, features)
        params = reference.init(keys[2], carry, inputs, resets)
        fns = {"flax": gradient_fn(reference, carry, inputs, resets), "ours": gradient_fn(_Ours(layer, features), carry,
                                                                                          inputs, resets)}
        best = dict.fromkeys(fns, float("inf"))
        for _ in range(args.repeats):
            for name, fn in fns.items():
                best[name] = min(best[name], rate(fn, (params, inputs), args.min_time))
        print(f"{label:<16} {layer.__name__ + '-' + str(features):<9} {f'{steps}x{actors}':>8} "
              f"{1e3 * best['flax']:>8.1f} {1e3 * best['ours']:>8.1f} {best['flax'] / best['ours']:>5.2f}x", flush=True)


if __name__ == "__main__":
    main()
