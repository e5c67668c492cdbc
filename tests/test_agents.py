"""Agents: distributions, recurrent actor-critics and PPO against hand-worked answers (tiny sizes)."""

import functools
import operator

import jax
import jax.numpy as jnp
import numpy as np
import flax.linen as nn
import optax
import pytest
from flax.training.train_state import TrainState

from sfl_cli import config as configuration, envs
from sfl_cli.agents import Categorical, DiagGaussian, Transition, gae, loss_fn, make_optimizer, update
from sfl_cli.agents.networks import GRU, LSTM
from sfl_cli.envs import jaxnav
from sfl_cli.envs.minigrid import dynamics as minigrid_dynamics
from sfl_cli.envs.minigrid.dynamics import Observation

TINY = {
    "minigrid": {"conv_features": 2, "dir_features": 3, "lstm_size": 4, "head_size": 5},
    "jaxnav": {"hidden_size": 8, "gru_size": 6, "head_size": 4},
}


def network(env_name: str, **sizes):
    """The actor-critic module env `env_name` declares, of these sizes."""
    return envs.env_class(env_name).network(**sizes)


# --- GAE ---------------------------------------------------------------------------------------------

def test_gae_hand_worked_with_a_done_in_the_middle():
    # column 0: done at t=1 cuts the bootstrap; column 1: no done (γ=0.9, λ=0.8, so γλ=0.72)
    rewards = jnp.array([[1.0, 0.0], [2.0, 0.0], [3.0, 1.0]])
    values = jnp.array([[0.5, 0.0], [1.0, 0.0], [1.5, 0.0]])
    dones = jnp.array([[False, False], [True, False], [False, False]])
    last_value = jnp.array([2.0, 0.0])
    adv, targets = gae(rewards, values, dones, last_value, gamma=0.9, lam=0.8)
    # t=2: 3 + 0.9·2 − 1.5 = 3.3; t=1 (done): 2 − 1 = 1; t=0: (1 + 0.9·1 − 0.5) + 0.72·1 = 2.12
    np.testing.assert_allclose(adv[:, 0], [2.12, 1.0, 3.3], rtol=1e-6)
    np.testing.assert_allclose(adv[:, 1], [0.72**2, 0.72, 1.0], rtol=1e-6)
    np.testing.assert_allclose(targets[:, 0], [2.62, 2.0, 4.8], rtol=1e-6)


# --- distributions -----------------------------------------------------------------------------------

def test_categorical_closed_forms():
    probs = np.array([[0.2, 0.3, 0.5], [1 / 3, 1 / 3, 1 / 3]])
    pi = Categorical(logits=jnp.log(jnp.asarray(probs)))
    np.testing.assert_allclose(pi.log_prob(jnp.array([2, 0])), np.log([0.5, 1 / 3]), rtol=1e-6)
    np.testing.assert_allclose(pi.entropy(), -(probs * np.log(probs)).sum(-1), rtol=1e-6)
    np.testing.assert_array_equal(pi.mode(), [2, 0])
    # an impossible action (-inf logit) adds nothing to the entropy: H of a fair coin
    coin = Categorical(logits=jnp.array([0.0, 0.0, -jnp.inf]))
    np.testing.assert_allclose(coin.entropy(), np.log(2), rtol=1e-6)
    samples = jax.vmap(Categorical(logits=jnp.log(jnp.asarray(probs[0]))).sample)(
        jax.random.split(jax.random.PRNGKey(0), 20000)
    )
    np.testing.assert_allclose(np.bincount(samples, minlength=3) / 20000, probs[0], atol=0.015)


def test_diag_gaussian_closed_forms():
    mean, log_std = jnp.array([[0.0, 1.0]]), jnp.array([[0.0, np.log(2.0)]])
    pi = DiagGaussian(mean=mean, log_std=log_std)
    # N(0.5; 0, 1) · N(2; 1, 2): log = (−0.125 − ½log2π) + (−0.125 − log 2 − ½log2π)
    np.testing.assert_allclose(pi.log_prob(jnp.array([[0.5, 2.0]])), [-0.25 - np.log(2) - np.log(2 * np.pi)],
                               rtol=1e-6)
    np.testing.assert_allclose(pi.entropy(), [0.5 * np.log(2 * np.pi * np.e) * 2 + np.log(2)], rtol=1e-6)
    np.testing.assert_array_equal(pi.mode(), mean)
    samples = jax.vmap(pi.sample)(jax.random.split(jax.random.PRNGKey(0), 20000))[:, 0]
    np.testing.assert_allclose(samples.mean(0), [0.0, 1.0], atol=0.05)
    np.testing.assert_allclose(samples.std(0), [1.0, 2.0], rtol=0.03)


# --- the clipped losses ------------------------------------------------------------------------------

def _fixed_apply(params, hidden, obs, resets):
    """A 'network' whose outputs are its parameters: the loss can be checked against hand values."""
    return hidden, Categorical(logits=params["logits"]), params["value"]


# four steps (T=1, B=4); the new policy picks action 0 with p=0.3 everywhere
RATIO = np.array([1.5, 1.5, 0.5, 1.1])  # old p = 0.3 / ratio
ADV = np.array([1.0, -1.0, 1.0, -1.0])  # mean 0, std 1: unchanged by normalisation
NEW_V, OLD_V, TARGET = np.array([0.5, 0.5, 0.1, -0.5]), np.zeros(4), np.array([1.0, 0.0, 1.0, -1.0])


def _case(extra=None):
    """The four hand-worked steps, plus optional extra (logit_p, ratio, adv, new_v, old_v, target, mask) steps."""
    rows = [(0.3, r, a, v, o, t, 1.0) for r, a, v, o, t in zip(RATIO, ADV, NEW_V, OLD_V, TARGET)]
    rows += extra or []
    p, ratio, adv, new_v, old_v, target, mask = (np.array(c, np.float32)[None] for c in zip(*rows))
    params = {"logits": jnp.log(jnp.stack([p, 1 - p], -1)), "value": jnp.asarray(new_v)}
    batch = Transition(obs=None, action=jnp.zeros(p.shape, jnp.int32), log_prob=jnp.log(p / ratio),
                       value=jnp.asarray(old_v), reward=jnp.zeros(p.shape), done=jnp.zeros(p.shape, bool),
                       reset=jnp.zeros(p.shape, bool), mask=jnp.asarray(mask))
    return params, batch, jnp.asarray(adv), jnp.asarray(target)


@jax.jit
def _loss_and_grad(params, batch, adv, target, vf_coef, ent_coef):
    """(total, metrics), grads of the loss with ε = 0.2; one compile per batch shape."""
    loss = functools.partial(loss_fn, apply_fn=_fixed_apply, hidden0=None, clip_eps=0.2)
    return jax.value_and_grad(
        lambda p: loss(p, batch=batch, advantages=adv, targets=target, vf_coef=vf_coef, ent_coef=ent_coef),
        has_aux=True,
    )(params)


def test_clipped_losses_hand_worked():
    (total, m), _ = _loss_and_grad(*_case(), 0.5, 0.01)
    # min(rA, clip(r)A): 1.2 (clipped above), −1.5 (pessimistic, unclipped), 0.5, −1.1 (inside the range)
    np.testing.assert_allclose(m["policy_loss"], -(1.2 - 1.5 + 0.5 - 1.1) / 4, rtol=1e-5)
    # v_clipped = 0.2, 0.2, 0.1, −0.2; max of squared errors: 0.64 (clip active), 0.25, 0.81, 0.64
    np.testing.assert_allclose(m["value_loss"], 0.5 * (0.64 + 0.25 + 0.81 + 0.64) / 4, rtol=1e-5)
    entropy = -(0.3 * np.log(0.3) + 0.7 * np.log(0.7))
    np.testing.assert_allclose(m["entropy"], entropy, rtol=1e-5)
    np.testing.assert_allclose(total, m["policy_loss"] + 0.5 * m["value_loss"] - 0.01 * entropy, rtol=1e-6)
    np.testing.assert_allclose(m["clip_fraction"], 0.75, rtol=1e-6)
    np.testing.assert_allclose(m["approx_kl"], np.mean(RATIO - 1 - np.log(RATIO)), rtol=1e-5)


def test_clipped_losses_pass_no_gradient_through_the_clipped_branch():
    _, grads = _loss_and_grad(*_case(), 1.0, 0.0)
    # value: d/dv ½(v−t)²/4 where the unclipped error wins; 0 where the (saturated) clipped one does
    np.testing.assert_allclose(grads["value"][0], [0.0, 0.5 / 4, -0.9 / 4, 0.0], atol=1e-6)
    # policy: step 0 is clipped (r > 1+ε with A > 0) and step 2 (r < 1−ε, A > 0) is not
    dlogit = np.abs(np.asarray(grads["logits"][0])).sum(-1)
    assert dlogit[0] == 0.0 and dlogit[1] > 0 and dlogit[2] > 0 and dlogit[3] > 0


def test_masked_out_steps_change_neither_loss_nor_gradient():
    wild = [(0.9, 7.0, 100.0, 5.0, -3.0, 50.0, 0.0), (0.01, 0.1, -40.0, -2.0, 1.0, 9.0, 0.0)]
    ((_, m0), g0), ((_, m1), g1) = _loss_and_grad(*_case(), 0.5, 0.01), _loss_and_grad(*_case(wild), 0.5, 0.01)
    for k in m0:
        np.testing.assert_allclose(m1[k], m0[k], rtol=1e-5, atol=1e-7, err_msg=k)
    np.testing.assert_allclose(g1["value"][0, :4], g0["value"][0], rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(g1["logits"][0, :4], g0["logits"][0], rtol=1e-5, atol=1e-8)
    np.testing.assert_array_equal(g1["value"][0, 4:], 0.0)
    np.testing.assert_array_equal(g1["logits"][0, 4:], 0.0)


# --- networks ----------------------------------------------------------------------------------------

def _obs(env_name, key, T, B):
    if env_name == "minigrid":
        k1, k2 = jax.random.split(key)
        return Observation(image=jax.random.randint(k1, (T, B, 5, 5, 3), 0, 9).astype(jnp.uint8),
                           agent_dir=jax.random.randint(k2, (T, B), 0, 4))
    return jax.random.normal(key, (T, B, 205))


T, B = 4, 4  # every network test uses these shapes (or T = 1), so each env compiles its forward twice


@functools.cache
def _tiny(env_name):
    """(module, initial_hidden, params, apply); `apply` is compiled once per shape and also returns the
    conv layer's output (for the image-scaling check)."""
    module = network(env_name, **TINY[env_name])
    initial_hidden = module.initial_hidden
    params = jax.jit(module.init)(jax.random.PRNGKey(0), initial_hidden(B), _obs(env_name, jax.random.PRNGKey(1), T, B),
                                  jnp.zeros((T, B), bool))
    apply = jax.jit(functools.partial(module.apply, capture_intermediates=lambda mdl, _: mdl.name == "conv",
                                      mutable=["intermediates"]))
    return module, initial_hidden, params, apply


def _random_hidden(initial_hidden, key):
    zeros = initial_hidden(B)
    keys = jax.random.split(key, len(jax.tree.leaves(zeros)))
    return jax.tree.unflatten(jax.tree.structure(zeros), [jax.random.normal(k, z.shape)
                                                          for k, z in zip(keys, jax.tree.leaves(zeros))])


@pytest.mark.parametrize("env_name", ["minigrid", "jaxnav"])
def test_network_shapes(env_name):
    _, initial_hidden, params, apply = _tiny(env_name)
    (hidden, pi, value), _ = apply(params, initial_hidden(B), _obs(env_name, jax.random.PRNGKey(2), T, B),
                                   jnp.zeros((T, B), bool))
    assert value.shape == (T, B)
    assert pi.log_prob(pi.mode()).shape == (T, B) and pi.entropy().shape == (T, B)
    assert jax.tree.structure(hidden) == jax.tree.structure(initial_hidden(B))
    if env_name == "minigrid":
        assert pi.logits.shape == (T, B, 7)
        assert [h.shape for h in hidden] == [(B, 4), (B, 4)]  # LSTM (c, h)
    else:
        assert pi.mean.shape == pi.log_std.shape == (T, B, 2)
        assert hidden.shape == (B, 6)
        np.testing.assert_array_equal(pi.log_std, 0.0)  # state-independent log-std, initialised at 0


@pytest.mark.parametrize("env_name", ["minigrid", "jaxnav"])
def test_reset_makes_the_rest_of_the_sequence_start_fresh(env_name):
    _, initial_hidden, params, apply = _tiny(env_name)
    t = 2
    obs = _obs(env_name, jax.random.PRNGKey(3), T, B)
    resets = jnp.zeros((T, B), bool).at[t, 1].set(True)  # only env 1 starts a new episode at t
    (_, pi, value), _ = apply(params, _random_hidden(initial_hidden, jax.random.PRNGKey(4)), obs, resets)
    # a fresh start (zero state) on obs[t:], padded to the same length so nothing recompiles
    tail = jax.tree.map(lambda x: jnp.roll(x, -t, axis=0), obs)
    (_, pi_fresh, value_fresh), _ = apply(params, initial_hidden(B), tail, jnp.zeros((T, B), bool))
    np.testing.assert_allclose(value[t:, 1], value_fresh[:T - t, 1], rtol=1e-5, atol=1e-6)
    for leaf, fresh in zip(jax.tree.leaves(pi), jax.tree.leaves(pi_fresh)):
        np.testing.assert_allclose(leaf[t:, 1], fresh[:T - t, 1], rtol=1e-5, atol=1e-6)
    # the others carried their (random) state on, so they differ from a fresh start
    assert not np.allclose(value[t:, 0], value_fresh[:T - t, 0], atol=1e-4)


@pytest.mark.parametrize("env_name", ["minigrid", "jaxnav"])
def test_sequence_equals_step_by_step(env_name):
    _, initial_hidden, params, apply = _tiny(env_name)
    obs = _obs(env_name, jax.random.PRNGKey(5), T, B)
    resets = jax.random.bernoulli(jax.random.PRNGKey(6), 0.3, (T, B))
    hidden0 = _random_hidden(initial_hidden, jax.random.PRNGKey(7))
    (hidden_seq, _, value_seq), _ = apply(params, hidden0, obs, resets)
    hidden, values = hidden0, []
    for t in range(T):
        (hidden, _, value), _ = apply(params, hidden, jax.tree.map(operator.itemgetter(slice(t, t + 1)), obs),
                                     resets[t:t + 1])
        values.append(value[0])
    np.testing.assert_allclose(np.stack(values), value_seq, rtol=1e-5, atol=1e-6)
    for a, b in zip(jax.tree.leaves(hidden), jax.tree.leaves(hidden_seq)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


class _FlaxCellOverTime(nn.Module):
    """The recurrent layer as it was: flax's cell stepped by `nn.scan`, the carry zeroed where `resets`."""

    cell: type
    features: int

    @nn.compact
    def __call__(self, carry, inputs, resets):
        def step(cell, carry, x):
            inputs_t, resets_t = x
            carry = jax.tree.map(lambda c: jnp.where(resets_t[..., None], 0.0, c), carry)
            return cell(carry, inputs_t)

        scan = nn.scan(step, variable_broadcast="params", split_rngs={"params": False}, in_axes=0, out_axes=0)
        return scan(self.cell(self.features, name="cell"), carry, (inputs, resets))


class _Ours(nn.Module):
    layer: type
    features: int

    @nn.compact
    def __call__(self, carry, inputs, resets):
        return self.layer(self.features, name="cell")(carry, inputs, resets)


@pytest.mark.parametrize("layer,cell", [(LSTM, nn.OptimizedLSTMCell), (GRU, nn.GRUCell)], ids=["lstm", "gru"])
def test_recurrent_layers_equal_flax_cells_stepped_in_a_scan_forward_and_backward(layer, cell):
    steps, batch, inputs_size, features = 7, 3, 5, 6
    keys = jax.random.split(jax.random.PRNGKey(11), 4)
    inputs = jax.random.normal(keys[0], (steps, batch, inputs_size))
    resets = jax.random.bernoulli(keys[1], 0.3, (steps, batch)).at[0, 0].set(True).at[3].set(True)
    carry = jax.random.normal(keys[2], (batch, features))
    carry = (carry, -carry) if layer is LSTM else carry
    reference = _FlaxCellOverTime(cell, features)
    params = reference.init(keys[3], carry, inputs, resets)
    # the same parameter tree, initialised to the same values: checkpoints load and runs start alike
    ours_params = _Ours(layer, features).init(keys[3], carry, inputs, resets)
    assert jax.tree.structure(ours_params) == jax.tree.structure(params)
    for a, b in zip(jax.tree.leaves(ours_params), jax.tree.leaves(params)):
        np.testing.assert_array_equal(a, b)

    def loss(module, params, inputs):
        carry_out, outputs = module.apply(params, carry, inputs, resets)
        return jnp.sum(outputs * jnp.arange(features)) + sum(jnp.sum(c ** 2) for c in jax.tree.leaves(carry_out)), \
            (carry_out, outputs)

    (_, expected), expected_grads = jax.jit(jax.value_and_grad(functools.partial(loss, reference), (0, 1),
                                                               has_aux=True))(params, inputs)
    assert not np.allclose(expected[1][4, 1], expected[1][2, 1])  # the layer does depend on its inputs
    (_, got), grads = jax.jit(jax.value_and_grad(functools.partial(loss, _Ours(layer, features)), (0, 1),
                                                 has_aux=True))(params, inputs)
    # float32 within tolerance: the input projection is one [T·B, F] matmul instead of T [B, F] ones, and
    # the hand-written backward pass sums the kernel's gradient over all steps in one matmul
    for a, b in zip(jax.tree.leaves((got, grads)), jax.tree.leaves((expected, expected_grads)), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    # where a reset falls, the output is the cell's from a zero state
    _, fresh = reference.apply(params, jax.tree.map(jnp.zeros_like, carry), inputs[3:], resets[3:])
    np.testing.assert_allclose(got[1][3:], fresh, rtol=1e-5, atol=1e-6)


def test_minigrid_image_is_scaled_by_ten():
    _, initial_hidden, params, apply = _tiny("minigrid")
    obs = _obs("minigrid", jax.random.PRNGKey(8), T, B)
    conv = params["params"]["conv"]
    expected = jax.lax.conv_general_dilated(obs.image[0].astype(jnp.float32) / 10.0, conv["kernel"], (1, 1), "VALID",
                                            dimension_numbers=("NHWC", "HWIO", "NHWC")) + conv["bias"]
    _, state = apply(params, initial_hidden(B), obs, jnp.zeros((T, B), bool))
    np.testing.assert_allclose(state["intermediates"]["conv"]["__call__"][0][0], expected, rtol=1e-5, atol=1e-6)


def test_each_env_builds_its_network_with_its_observations_and_actions():
    """The networks import no env: each env gives its module the view's side, the number of actions or the
    length of an observation (Minigrid: a 5×5 view, 7 actions; JaxNav: 200 beams + 5 = 205; XLand: 5×5)."""
    minigrid = network("minigrid")
    assert (minigrid.view, minigrid.num_actions) == (minigrid_dynamics.VIEW, minigrid_dynamics.NUM_ACTIONS) == (5, 7)
    assert network("jaxnav").obs_dim == jaxnav.obs_size(jaxnav.Params()) == 205
    assert network("xland").view == 5
    assert network("jaxnav-multi") == network("jaxnav")


def test_flops_per_step_hand_count():
    # minigrid: conv 9 positions·2·27 = 486, dir 4·3 = 12, LSTM 4·(18+3+4)·4 = 400,
    # actor 4·5 + 5·7 = 55, critic 4·5 + 5 = 25 → 978 MACs
    assert network("minigrid", **TINY["minigrid"]).flops_per_step() == 2 * 978
    # jaxnav: embed 205·8 = 1640, GRU 3·(8+6)·6 = 252, actor 6·4 + 4·2 = 32, critic 6·4 + 4 = 28 → 1952 MACs
    assert network("jaxnav", **TINY["jaxnav"]).flops_per_step() == 2 * 1952
    assert network("jaxnav", **TINY["jaxnav"]).flops_per_step(obs_dim=10) == 2 * (1952 - 195 * 8)
    for env_name in ["minigrid", "jaxnav", "jaxnav-multi"]:
        cpu = configuration.preset(env_name, "dr", "cpu")["network"]
        assert network(env_name, **cpu).flops_per_step() < network(env_name).flops_per_step()


# --- the update --------------------------------------------------------------------------------------

def _rollout_batch(env_name):
    """A fixed batch whose log-probs and values come from the initial network."""
    module, initial_hidden, params, apply = _tiny(env_name)
    keys = jax.random.split(jax.random.PRNGKey(9), 4)
    obs = _obs(env_name, keys[0], T, B)
    resets = jnp.zeros((T, B), bool).at[0].set(True).at[2, 1].set(True)
    hidden0 = initial_hidden(B)
    (_, pi, values), _ = apply(params, hidden0, obs, resets)
    actions = pi.sample(keys[1])
    rewards = jax.random.normal(keys[2], (T, B))
    dones = jnp.zeros((T, B), bool).at[1, 1].set(True)
    mask = jnp.ones((T, B)).at[3, 2].set(0.0)
    batch = Transition(obs=obs, action=actions, log_prob=pi.log_prob(actions), value=values, reward=rewards,
                       done=dones, reset=resets, mask=mask)
    adv, targets = gae(rewards, values, dones, jnp.zeros(B), 0.99, 0.95)
    return module, params, hidden0, batch, adv, targets


# Minigrid, so the hidden state (LSTM (c, h)) and the observation (image, agent_dir) are both pytrees
COEFS = {"clip_eps": 0.2, "vf_coef": 0.5, "ent_coef": 0.01}


@functools.cache
def _full_batch_loss_and_grad():
    module = _tiny("minigrid")[0]
    return jax.jit(jax.value_and_grad(functools.partial(loss_fn, apply_fn=module.apply, **COEFS), has_aux=True))


def test_update_reduces_the_loss_on_a_fixed_batch_and_jits():
    module, params, hidden0, batch, adv, targets = _rollout_batch("minigrid")
    tx = make_optimizer(1e-2, 1e-5, 0.5, anneal_lr=True, total_updates=10, epochs=2, minibatches=2)
    state = TrainState.create(apply_fn=module.apply, params=params, tx=tx)
    run = jax.jit(functools.partial(update, epochs=2, minibatches=2, **COEFS))

    def full_loss(p):
        return _full_batch_loss_and_grad()(p, hidden0=hidden0, batch=batch, advantages=adv, targets=targets)[0][0]

    losses, rng = [full_loss(state.params)], jax.random.PRNGKey(10)
    for _ in range(4):
        rng, key = jax.random.split(rng)
        state, metrics = run(key, state, hidden0, batch, adv, targets)
        losses.append(full_loss(state.params))
    assert state.step == 4 * 2 * 2
    assert losses[-1] < losses[0] - 0.05, losses
    assert set(metrics) >= {"policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction", "grad_norm"}
    assert all(np.isfinite(v) for v in jax.tree.leaves(metrics))


def test_update_with_one_minibatch_is_one_gradient_step_on_the_whole_batch():
    module, params, hidden0, batch, adv, targets = _rollout_batch("minigrid")
    state = TrainState.create(apply_fn=module.apply, params=params, tx=optax.sgd(0.1))
    run = jax.jit(functools.partial(update, epochs=1, minibatches=1, **COEFS))
    new_state, metrics = run(jax.random.PRNGKey(11), state, hidden0, batch, adv, targets)
    (_, expected), grads = _full_batch_loss_and_grad()(params, hidden0=hidden0, batch=batch, advantages=adv,
                                                       targets=targets)
    # one minibatch holds every actor (in permuted order): the loss is a mean, so the order cannot matter
    for a, b in zip(jax.tree.leaves(new_state.params), jax.tree.leaves(state.apply_gradients(grads=grads).params)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(metrics["loss"], expected["loss"], rtol=1e-5)


def test_update_rejects_uneven_minibatches():
    module, params, hidden0, batch, adv, targets = _rollout_batch("minigrid")
    state = TrainState.create(apply_fn=module.apply, params=params, tx=optax.sgd(0.1))
    with pytest.raises(ValueError, match="do not split"):
        update(jax.random.PRNGKey(0), state, hidden0, batch, adv, targets, 1, 3, 0.2, 0.5, 0.0)


def test_optimizer_anneals_lr_linearly_to_zero():
    tx = make_optimizer(1.0, 1e-8, 1e9, anneal_lr=True, total_updates=2, epochs=1, minibatches=2)
    params = jnp.zeros(())
    opt_state, steps = tx.init(params), []
    for _ in range(4):
        updates, opt_state = tx.update(jnp.ones(()), opt_state, params)
        steps.append(float(updates))
    # Adam's first steps move by ≈ lr, and lr goes 1, 0.75, 0.5, 0.25 over the 4 optimizer steps
    np.testing.assert_allclose(steps, [-1.0, -0.75, -0.5, -0.25], rtol=1e-4)


def test_optimizer_clips_the_global_norm_before_adam():
    # gradients 10 then 1 are both clipped to norm 0.5, so Adam sees a constant gradient and its second
    # step is exactly −lr; unclipped, the change of gradient would make it differ
    for max_norm, expect_constant in [(0.5, True), (1e9, False)]:
        tx = make_optimizer(1.0, 1e-8, max_norm, anneal_lr=False, total_updates=1, epochs=1, minibatches=1)
        params = jnp.zeros(())
        opt_state = tx.init(params)
        _, opt_state = tx.update(jnp.array(10.0), opt_state, params)
        second, _ = tx.update(jnp.array(1.0), opt_state, params)
        assert np.isclose(float(second), -1.0, rtol=1e-4) == expect_constant
