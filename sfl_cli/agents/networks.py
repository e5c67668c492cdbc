"""Recurrent actor-critics of the published experiments (SPEC §4), time-major.

Every network maps `(hidden [B...], obs [T, B...], resets bool [T, B...])` to
`(new_hidden, distribution over [T, B...], value [T, B...])`. `resets[t]` is True where `obs[t]` is the
first observation of an episode (of a trial, for XLand): the recurrent state is zeroed *before* that step
is processed, which is the state `initial_hidden` gives. Layer order, activations and initialisation
follow the published code (JaxUED's `maze_plr.py` ActorCritic for Minigrid, the SFL repository's
`ActorCriticRNN` for JaxNav, xland-minigrid's meta-RL baseline `ActorCriticRNN` for XLand), including its
orthogonal gain of 2 (not √2) on the first layer of each head. Layers the published code left at flax's
defaults (the Minigrid conv and LSTM, the GRU, the embeddings) keep those defaults.

Sizes are module fields, so a smaller network (`NETWORK_PRESETS["cpu"]`) is only different config.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax.linen.initializers import constant, orthogonal

from sfl_cli.agents.distributions import Categorical, DiagGaussian
from sfl_cli.envs.jaxnav import Params as JaxNavParams
from sfl_cli.envs.jaxnav import obs_size
from sfl_cli.envs.minigrid.dynamics import NUM_ACTIONS, VIEW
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

NETWORK_PRESETS = {
    "published": {"minigrid": {}, "jaxnav": {}, "jaxnav-multi": {}, "xland": {}},
    "cpu": {
        "minigrid": {"lstm_size": 64},
        "jaxnav": {"hidden_size": 64, "gru_size": 64, "head_size": 64},
        "jaxnav-multi": {"hidden_size": 64, "gru_size": 64, "head_size": 64},
        "xland": {"gru_size": 64, "head_size": 64},
    },
}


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


def reset_scan(cell: nn.RNNCellBase, carry, inputs, resets):
    """Runs `cell` over the time axis of `(inputs [T, B..., F], resets [T, B...])`, zeroing the carry
    where `resets` is True before each step (PureJaxRL's ScannedRNN). Call inside a compact method."""

    def step(cell, carry, x):
        inputs_t, resets_t = x
        return cell(_zero_where(resets_t, carry), inputs_t)

    scan = nn.scan(step, variable_broadcast="params", split_rngs={"params": False}, in_axes=0, out_axes=0)
    return scan(cell, carry, (inputs, resets))


class MinigridActorCritic(nn.Module):
    """obs: `image` uint8 [T, B, 5, 5, 3], `agent_dir` int32 [T, B]. Hidden: LSTM carry (c, h), each [B, lstm_size]."""

    conv_features: int = 16
    dir_features: int = 5
    lstm_size: int = 256
    head_size: int = 32
    num_actions: int = NUM_ACTIONS

    @nn.compact
    def __call__(self, hidden, obs, resets):
        image = obs.image.astype(jnp.float32) / IMAGE_SCALE
        image = nn.Conv(self.conv_features, (CONV_KERNEL, CONV_KERNEL), padding="VALID", name="conv")(image)
        image = nn.relu(image.reshape(*image.shape[:-3], -1))
        direction = _dense(self.dir_features, EMBED_GAIN, "dir_embed")(jax.nn.one_hot(obs.agent_dir, DIR_COUNT))
        embedding = jnp.concatenate([image, direction], axis=-1)

        hidden, embedding = reset_scan(nn.OptimizedLSTMCell(self.lstm_size, name="lstm"), hidden, embedding, resets)

        return (hidden, *_categorical_heads(embedding, self.head_size, self.num_actions, nn.relu))

    def initial_hidden(self, batch_size: int):
        zeros = jnp.zeros((batch_size, self.lstm_size), jnp.float32)
        return zeros, zeros


class JaxNavActorCritic(nn.Module):
    """obs float32 [T, B, 205] (one robot per batch entry). Hidden: GRU state [B, gru_size]."""

    hidden_size: int = 512
    gru_size: int = 512
    head_size: int = 512
    action_dim: int = 2

    @nn.compact
    def __call__(self, hidden, obs, resets):
        embedding = nn.relu(_dense(self.hidden_size, EMBED_GAIN, "embed")(obs))

        hidden, embedding = reset_scan(nn.GRUCell(self.gru_size, name="gru"), hidden, embedding, resets)

        actor = nn.relu(_dense(self.head_size, HEAD_GAIN, "actor0")(embedding))
        mean = _dense(self.action_dim, ACTOR_GAIN, "actor1")(actor)
        log_std = self.param("log_std", nn.initializers.zeros, (self.action_dim,))
        critic = nn.relu(_dense(self.head_size, HEAD_GAIN, "critic0")(embedding))
        value = _dense(1, CRITIC_GAIN, "critic1")(critic)[..., 0]
        return hidden, DiagGaussian(mean=mean, log_std=jnp.broadcast_to(log_std, mean.shape)), value

    def initial_hidden(self, batch_size: int):
        return jnp.zeros((batch_size, self.gru_size), jnp.float32)


class XLandActorCritic(nn.Module):
    """Meta-RL (obs: `rollout.TrialObs`): the symbolic view uint8 [T, B, 5, 5, 2] (tile, colour), each channel
    embedded, then three 2×2 valid convolutions with ReLU and a flatten; ⊕ the embedded previous action ⊕
    the previous reward; -> GRU -> actor and critic heads (Dense, tanh) -> 6 logits and a value.
    Hidden: GRU state [B, gru_size]."""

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

        hidden, embedding = reset_scan(nn.GRUCell(self.gru_size, name="gru"), hidden, embedding, resets)

        return (hidden, *_categorical_heads(embedding, self.head_size, self.num_actions, nn.tanh))

    def initial_hidden(self, batch_size: int):
        return jnp.zeros((batch_size, self.gru_size), jnp.float32)


_NETWORKS = {"minigrid": MinigridActorCritic, "jaxnav": JaxNavActorCritic, "jaxnav-multi": JaxNavActorCritic,
             "xland": XLandActorCritic}


def make_network(env_name: str, **network_config):
    """-> (module, initial_hidden(batch_size)). `network_config` sets the module's size fields."""
    if env_name not in _NETWORKS:
        raise SflError(f"no network for env {env_name!r}; known: {', '.join(_NETWORKS)}")
    module = _NETWORKS[env_name](**network_config)
    return module, module.initial_hidden


def _lstm_macs(inputs, size):
    return 4 * (inputs + size) * size


def _gru_macs(inputs, size):
    return 3 * (inputs + size) * size


def flops_per_step(env_name: str, obs_dim: int | None = None, **network_config) -> int:
    """2 × multiply-accumulates of one forward step for one actor: the matrix products only (biases,
    activations, embedding look-ups and the recurrent cells' elementwise gating are not counted). `obs_dim` is JaxNav's
    observation length (default: the default env's 205)."""
    module, _ = make_network(env_name, **network_config)
    if isinstance(module, XLandActorCritic):
        from sfl_cli.envs import xland

        side, channels, conv = xland.VIEW, 2 * module.embed_size, 0
        for features in module.conv_features:
            side -= XLAND_KERNEL - 1
            conv += side**2 * features * XLAND_KERNEL**2 * channels
            channels = features
        inputs = side**2 * channels + module.embed_size + 1
        core, heads_in, out = conv + _gru_macs(inputs, module.gru_size), module.gru_size, module.num_actions
    elif isinstance(module, MinigridActorCritic):
        conv_out = (VIEW - CONV_KERNEL + 1) ** 2
        conv = conv_out * module.conv_features * CONV_KERNEL**2 * 3
        direction = DIR_COUNT * module.dir_features
        recurrent = _lstm_macs(conv_out * module.conv_features + module.dir_features, module.lstm_size)
        core, heads_in, out = conv + direction + recurrent, module.lstm_size, module.num_actions
    else:
        obs_dim = obs_size(JaxNavParams()) if obs_dim is None else obs_dim
        embed = obs_dim * module.hidden_size
        core, heads_in, out = embed + _gru_macs(module.hidden_size, module.gru_size), module.gru_size, module.action_dim
    heads = 2 * heads_in * module.head_size + module.head_size * (out + 1)
    return 2 * (core + heads)
