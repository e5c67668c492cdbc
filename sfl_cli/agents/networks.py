"""Recurrent actor-critics of the published experiments (paper Appendix C), time-major.

Every network maps `(hidden [B...], obs [T, B...], resets bool [T, B...])` to
`(new_hidden, distribution over [T, B...], value [T, B...])`. `resets[t]` is True where `obs[t]` is the
first observation of an episode (of a trial, for XLand): the recurrent state is zeroed *before* that step
is processed, which is the state `initial_hidden` gives. Layer order, activations and initialisation
follow the published code (JaxUED's `maze_plr.py` ActorCritic for Minigrid, the SFL repository's
`ActorCriticRNN` for JaxNav, xland-minigrid's meta-RL baseline `ActorCriticRNN` for XLand), including its
orthogonal gain of 2 (not √2) on the first layer of each head. Layers the published code left at flax's
defaults (the Minigrid conv and LSTM, the GRU, the embeddings) keep those defaults.

Sizes are module fields, so a smaller network (the cpu preset's) is only different config. What a module
needs to know of its env's observations and actions (the view's side, the number of actions, the length of
a flat observation) is a field too: each env class builds its module with them (`Environment.network`), so
this module imports no env.

Each module counts its own `flops_per_step(obs_dim=None)`: 2 × multiply-accumulates of one forward step for
one actor, the matrix products only (biases, activations, embedding look-ups and the recurrent cells'
elementwise gating are not counted). `obs_dim` is the length of a flat observation where the network reads
one (JaxNav's default: its `obs_dim` field; the vector network needs it given).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax.linen.initializers import constant, orthogonal
from flax.linen.linear import default_kernel_init
from flax.linen.recurrent import DenseParams

from sfl_cli.agents.distributions import Categorical, DiagGaussian
from sfl_cli.errors import SflError

IMAGE_SCALE = 10.0  # the paper divided Minigrid's uint8 image by 10 (JaxUED's `normalize_obs`)
EMBED_GAIN = np.sqrt(2)
HEAD_GAIN = 2.0  # the published heads' first layer: orthogonal(2)
ACTOR_GAIN = 0.01
CRITIC_GAIN = 1.0
DIR_COUNT = 4
CONV_KERNEL = 3
XLAND_KERNEL = 2
# xminigrid's NUM_ACTIONS, NUM_TILES and NUM_COLORS (tests check them): importing xminigrid.core.constants
# creates jax arrays, which must not happen before `jax.distributed.initialize`.
XLAND_ACTIONS, XLAND_TILES, XLAND_COLOURS = 6, 13, 12

def _dense(features, gain, name):
    return nn.Dense(features, kernel_init=orthogonal(gain), bias_init=constant(0.0), name=name)


def _categorical_heads(embedding, head_size: int, num_actions: int, activation):
    """The discrete actor and critic heads (one hidden layer each), called inside a module's compact
    `__call__`: -> (Categorical over `num_actions`, value)."""
    actor = activation(_dense(head_size, HEAD_GAIN, "actor0")(embedding))
    logits = _dense(num_actions, ACTOR_GAIN, "actor1")(actor)
    critic = activation(_dense(head_size, HEAD_GAIN, "critic0")(embedding))
    return Categorical(logits=logits), _dense(1, CRITIC_GAIN, "critic1")(critic)[..., 0]


def _zero_where(resets, carry):
    return jax.tree.map(lambda c: jnp.where(resets[..., None], jnp.zeros_like(c), c), carry)


def _stacked_params(inputs, features: int, names: tuple, biased: tuple, kernel_init):
    """The parameters of flax Dense layers `names` on `inputs` (those in `biased` with a bias), created
    as flax's recurrent cells create them (same names, shapes and initialisers) -> (their kernels
    concatenated along the output axis [in, len(names)·features], their biases concatenated)."""
    params = [DenseParams(features, use_bias=name in biased, kernel_init=kernel_init, name=name)(inputs)
              for name in names]
    biases = [bias for _, bias in params if bias is not None]
    return jnp.concatenate([kernel for kernel, _ in params], axis=-1), jnp.concatenate(biases) if biases else None


def _recurrent_scan(gates, gates_vjp):
    """A recurrent layer's time scan with a hand-written backward pass, for a cell whose carry is a tuple
    ending in the state h that the one recurrent matmul reads: `pre = h·kernel + bias`, then
    `gates(pre, projected_t, carry) -> (new carry, output, saved)`, and
    `gates_vjp(saved, carry, d_new_carry, d_output) -> (d_pre, d_projected_t, d_carry apart from pre)`.

    -> `scan(kernel, bias, projected [T, B, G], resets [T, B], carry) -> (carry, outputs [T, B, H])`, the
    carry zeroed where `resets` is True before each step. The backward scan does only d_pre·kernelᵀ and
    the cells' elementwise work per step; the kernel's and bias's gradients are one matmul and one sum
    over all steps after it (autodiff of the scan would accumulate them one small product per step)."""

    def forward(kernel, bias, projected, resets, carry):
        def step(carry, x):
            projected_t, resets_t = x
            carry = _zero_where(resets_t, carry)
            new_carry, output, saved = gates(carry[-1] @ kernel + bias, projected_t, carry)
            return new_carry, (output, (carry, saved))

        carry, (outputs, residuals) = jax.lax.scan(step, carry, (projected, resets))
        return (carry, outputs), residuals

    @jax.custom_vjp
    def scan(kernel, bias, projected, resets, carry):
        return forward(kernel, bias, projected, resets, carry)[0]

    def scan_fwd(kernel, bias, projected, resets, carry):
        outputs, residuals = forward(kernel, bias, projected, resets, carry)
        return outputs, (kernel, resets, residuals)

    def scan_bwd(residuals, cotangents):
        kernel, resets, (carries, saved) = residuals
        d_final, d_outputs = cotangents

        def step(d_carry, x):
            d_output, resets_t, carry, saved_t = x
            d_pre, d_projected, d_before = gates_vjp(saved_t, carry, d_carry, d_output)
            d_before = (*d_before[:-1], d_before[-1] + d_pre @ kernel.T)
            return _zero_where(resets_t, d_before), (d_pre, d_projected)

        d_carry, (d_pre, d_projected) = jax.lax.scan(step, d_final, (d_outputs, resets, carries, saved), reverse=True)
        flat = lambda x: x.reshape(-1, x.shape[-1])
        return flat(carries[-1]).T @ flat(d_pre), jnp.sum(flat(d_pre), axis=0), d_projected, None, d_carry

    scan.defvjp(scan_fwd, scan_bwd)
    return scan


def _lstm_gates(pre, projected, carry):
    c, _ = carry
    i, f, g, o = jnp.split(pre + projected, 4, axis=-1)
    i, f, g, o = nn.sigmoid(i), nn.sigmoid(f), jnp.tanh(g), nn.sigmoid(o)
    c = f * c + i * g
    tanh_c = jnp.tanh(c)
    h = o * tanh_c
    return (c, h), h, (i, f, g, o, tanh_c)


def _lstm_gates_vjp(saved, carry, d_carry, d_output):
    i, f, g, o, tanh_c = saved
    d_c, d_h = d_carry
    d_h = d_h + d_output
    d_c = d_c + d_h * o * (1 - tanh_c * tanh_c)
    d_pre = jnp.concatenate([d_c * g * i * (1 - i), d_c * carry[0] * f * (1 - f), d_c * i * (1 - g * g),
                             d_h * tanh_c * o * (1 - o)], axis=-1)
    return d_pre, d_pre, (d_c * f, jnp.zeros_like(d_h))


def _gru_gates(pre, projected, carry):
    (h,) = carry
    x_r, x_z, x_n = jnp.split(projected, 3, axis=-1)
    h_r, h_z, h_n = jnp.split(pre, 3, axis=-1)
    r, z = nn.sigmoid(x_r + h_r), nn.sigmoid(x_z + h_z)
    n = jnp.tanh(x_n + r * h_n)
    h = (1.0 - z) * n + z * h
    return (h,), h, (r, z, n, h_n)


def _gru_gates_vjp(saved, carry, d_carry, d_output):
    r, z, n, h_n = saved
    d_h = d_carry[0] + d_output
    d_n = d_h * (1.0 - z) * (1 - n * n)
    d_r = d_n * h_n * r * (1 - r)
    d_z = d_h * (carry[0] - n) * z * (1 - z)
    return jnp.concatenate([d_r, d_z, d_n * r], axis=-1), jnp.concatenate([d_r, d_z, d_n], axis=-1), (d_h * z,)


_lstm_scan = _recurrent_scan(_lstm_gates, _lstm_gates_vjp)
_gru_scan = _recurrent_scan(_gru_gates, _gru_gates_vjp)


class LSTM(nn.Module):
    """flax's `OptimizedLSTMCell` over the time axis of `(inputs [T, B..., F], resets [T, B...])`, the carry
    (c, h) zeroed where `resets` is True before each step, with flax's parameters (the same names,
    shapes and initialisers, so checkpoints of the cell load). The input projection x·W_i of every step
    is one matmul before the scan; only h·W_h + b is inside it, and the backward pass is
    `_recurrent_scan`'s. -> (carry, outputs [T, B..., features])."""

    features: int

    @nn.compact
    def __call__(self, carry, inputs, resets):
        kernel_i, _ = _stacked_params(inputs, self.features, ("ii", "if", "ig", "io"), (), default_kernel_init)
        gates_h = ("hi", "hf", "hg", "ho")
        kernel_h, bias_h = _stacked_params(carry[1], self.features, gates_h, gates_h, orthogonal())
        return _lstm_scan(kernel_h, bias_h, inputs @ kernel_i, resets, tuple(carry))


class GRU(nn.Module):
    """flax's `GRUCell` over the time axis, as `LSTM`: x·W_i + b_i of every step in one matmul before the
    scan, h·W_h inside it; flax's parameters (only `hn` of the recurrent layers has a bias)."""

    features: int

    @nn.compact
    def __call__(self, carry, inputs, resets):
        gates_i = ("ir", "iz", "in")
        kernel_i, bias_i = _stacked_params(inputs, self.features, gates_i, gates_i, default_kernel_init)
        kernel_h, bias_hn = _stacked_params(carry, self.features, ("hr", "hz", "hn"), ("hn",), orthogonal())
        bias_h = jnp.concatenate([jnp.zeros(2 * self.features, bias_hn.dtype), bias_hn])  # h·W_hr, h·W_hz: no bias
        (carry,), outputs = _gru_scan(kernel_h, bias_h, inputs @ kernel_i + bias_i, resets, (carry,))
        return carry, outputs


class MinigridActorCritic(nn.Module):
    """obs: `image` uint8 [T, B, view, view, 3], `agent_dir` int32 [T, B]. Hidden: LSTM carry (c, h), each
    [B, lstm_size]."""

    view: int  # the side of the agent's square view
    num_actions: int
    conv_features: int = 16
    dir_features: int = 5
    lstm_size: int = 256
    head_size: int = 32

    @nn.compact
    def __call__(self, hidden, obs, resets):
        image = obs.image.astype(jnp.float32) / IMAGE_SCALE
        image = nn.Conv(self.conv_features, (CONV_KERNEL, CONV_KERNEL), padding="VALID", name="conv")(image)
        image = nn.relu(image.reshape(*image.shape[:-3], -1))
        direction = _dense(self.dir_features, EMBED_GAIN, "dir_embed")(jax.nn.one_hot(obs.agent_dir, DIR_COUNT))
        embedding = jnp.concatenate([image, direction], axis=-1)

        hidden, embedding = LSTM(self.lstm_size, name="lstm")(hidden, embedding, resets)

        return (hidden, *_categorical_heads(embedding, self.head_size, self.num_actions, nn.relu))

    def initial_hidden(self, batch_size: int):
        zeros = jnp.zeros((batch_size, self.lstm_size), jnp.float32)
        return zeros, zeros

    def flops_per_step(self, obs_dim: int | None = None) -> int:
        conv_out = (self.view - CONV_KERNEL + 1) ** 2
        conv = conv_out * self.conv_features * CONV_KERNEL**2 * 3
        direction = DIR_COUNT * self.dir_features
        recurrent = _lstm_macs(conv_out * self.conv_features + self.dir_features, self.lstm_size)
        return 2 * (conv + direction + recurrent + _heads_macs(self.lstm_size, self.head_size, self.num_actions))


class JaxNavActorCritic(nn.Module):
    """obs float32 [T, B, obs_dim] (one robot per batch entry). Hidden: GRU state [B, gru_size]."""

    obs_dim: int  # the length of the env's observation under its default params (`flops_per_step`'s default)
    hidden_size: int = 512
    gru_size: int = 512
    head_size: int = 512
    action_dim: int = 2

    @nn.compact
    def __call__(self, hidden, obs, resets):
        embedding = nn.relu(_dense(self.hidden_size, EMBED_GAIN, "embed")(obs))

        hidden, embedding = GRU(self.gru_size, name="gru")(hidden, embedding, resets)

        actor = nn.relu(_dense(self.head_size, HEAD_GAIN, "actor0")(embedding))
        mean = _dense(self.action_dim, ACTOR_GAIN, "actor1")(actor)
        log_std = self.param("log_std", nn.initializers.zeros, (self.action_dim,))
        critic = nn.relu(_dense(self.head_size, HEAD_GAIN, "critic0")(embedding))
        value = _dense(1, CRITIC_GAIN, "critic1")(critic)[..., 0]
        return hidden, DiagGaussian(mean=mean, log_std=jnp.broadcast_to(log_std, mean.shape)), value

    def initial_hidden(self, batch_size: int):
        return jnp.zeros((batch_size, self.gru_size), jnp.float32)

    def flops_per_step(self, obs_dim: int | None = None) -> int:
        obs_dim = self.obs_dim if obs_dim is None else obs_dim
        core = obs_dim * self.hidden_size + _gru_macs(self.hidden_size, self.gru_size)
        return 2 * (core + _heads_macs(self.gru_size, self.head_size, self.action_dim))


class XLandActorCritic(nn.Module):
    """Meta-RL (obs: `rollout.TrialObs`): the symbolic view uint8 [T, B, 5, 5, 2] (tile, colour), each channel
    embedded, then three 2×2 valid convolutions with ReLU and a flatten; ⊕ the embedded previous action ⊕
    the previous reward; -> GRU -> actor and critic heads (Dense, tanh) -> 6 logits and a value.
    Hidden: GRU state [B, gru_size]."""

    view: int  # the side of the agent's square view
    embed_size: int = 16  # per view channel, and of the previous action
    conv_features: tuple = (16, 32, 64)
    gru_size: int = 1024
    head_size: int = 256
    num_actions: int = XLAND_ACTIONS

    @nn.compact
    def __call__(self, hidden, obs, resets):
        view = obs.obs.astype(jnp.int32)
        tiles = nn.Embed(XLAND_TILES, self.embed_size, name="tile_embed")(view[..., 0])
        colours = nn.Embed(XLAND_COLOURS, self.embed_size, name="colour_embed")(view[..., 1])
        image = jnp.concatenate([tiles, colours], axis=-1)
        for index, features in enumerate(self.conv_features):
            conv = nn.Conv(features, (XLAND_KERNEL, XLAND_KERNEL), padding="VALID", kernel_init=orthogonal(EMBED_GAIN),
                           bias_init=constant(0.0), name=f"conv{index}")
            image = nn.relu(conv(image))
        image = image.reshape(*image.shape[:-3], -1)
        action = nn.Embed(self.num_actions, self.embed_size, name="action_embed")(obs.prev_action)
        embedding = jnp.concatenate([image, action, obs.prev_reward[..., None].astype(jnp.float32)], axis=-1)

        hidden, embedding = GRU(self.gru_size, name="gru")(hidden, embedding, resets)

        return (hidden, *_categorical_heads(embedding, self.head_size, self.num_actions, nn.tanh))

    def initial_hidden(self, batch_size: int):
        return jnp.zeros((batch_size, self.gru_size), jnp.float32)

    def flops_per_step(self, obs_dim: int | None = None) -> int:
        side, channels, conv = self.view, 2 * self.embed_size, 0
        for features in self.conv_features:
            side -= XLAND_KERNEL - 1
            conv += side**2 * features * XLAND_KERNEL**2 * channels
            channels = features
        inputs = side**2 * channels + self.embed_size + 1
        core = conv + _gru_macs(inputs, self.gru_size)
        return 2 * (core + _heads_macs(self.gru_size, self.head_size, self.num_actions))


class VectorActorCritic(nn.Module):
    """A small network for plug-in envs (docs/extending.md): obs float32 [T, B, F], a flat feature vector ->
    Dense (ReLU) -> GRU -> actor and critic heads (ReLU) -> `num_actions` logits and a value, laid out and
    initialised as JaxNav's. Hidden: GRU state [B, gru_size]."""

    num_actions: int
    hidden_size: int = 64
    gru_size: int = 64
    head_size: int = 64

    @nn.compact
    def __call__(self, hidden, obs, resets):
        embedding = nn.relu(_dense(self.hidden_size, EMBED_GAIN, "embed")(obs.astype(jnp.float32)))
        hidden, embedding = GRU(self.gru_size, name="gru")(hidden, embedding, resets)
        return (hidden, *_categorical_heads(embedding, self.head_size, self.num_actions, nn.relu))

    def initial_hidden(self, batch_size: int):
        return jnp.zeros((batch_size, self.gru_size), jnp.float32)

    def flops_per_step(self, obs_dim: int | None = None) -> int:
        if obs_dim is None:
            raise SflError("VectorActorCritic.flops_per_step needs obs_dim, the length of the observation vector")
        core = obs_dim * self.hidden_size + _gru_macs(self.hidden_size, self.gru_size)
        return 2 * (core + _heads_macs(self.gru_size, self.head_size, self.num_actions))


def _lstm_macs(inputs, size):
    return 4 * (inputs + size) * size


def _gru_macs(inputs, size):
    return 3 * (inputs + size) * size


def _heads_macs(heads_in: int, head_size: int, out: int) -> int:
    """The actor's and critic's layers: heads_in -> head_size -> out (the actor) and 1 (the critic)."""
    return 2 * heads_in * head_size + head_size * (out + 1)

