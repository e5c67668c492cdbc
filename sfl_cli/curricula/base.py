"""The curriculum interface the trainer talks to. A curriculum is a small strategy over an explicit
state pytree; the trainer never looks inside it.

- `init(key)`: the initial state.
- `refresh(state, key, evaluate)`: a periodic phase run every `refresh_every` updates (None: never),
  outside the training step, with `evaluate(levels, key, regret=False) -> scores.EpisodeStats` [N]
  (levels [`num_levels`] rolled `rollout_steps` steps in batches of `score_batch`, counting the first
  `max_episodes` episodes: the keys of `refresh_settings`)
  rolling out the *current* policy on each level without gradients: the counts (`completed`,
  `successes`) only, or with `regret` also the values, advantages and returns the regret scores read.
- `levels_for_update(state, key, num_envs) -> (levels, state)`: what the next update trains on.
- `takes_gradient(state)`: whether this update applies its PPO step (Python True, or a traced bool:
  the robust methods learn only from replayed levels).
- `observe(state, levels, stats) -> state`: what it learns from the training rollout, called only when
  `observes_rollout` (`stats`: the rollout's per-env `scores.EpisodeStats`).
- `diagnostics(state) -> dict` of scalars, after `observe`.
- `buffer(state) -> (levels, columns) | None`: the levels to save, of ONE seed's state (host side,
  numpy), with per-level columns (e.g. score).
- `probe_levels(state, key, count)`: `count` levels drawn as the next update would draw them (the probe,
  one measurement for every curriculum); `buffer_sample(state, key, count) -> (levels, valid) | None`: a
  uniform sample of the curriculum's buffer (the whole buffer when it holds at most `count`), `valid`
  [count] marking the real levels.
- `scoring_env_steps`: env steps each `refresh` rolls without training on them (the compute ledger).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from sfl_cli import generate
from sfl_cli.curricula import scores

ALL_SCORES = (*scores.REGRET_SCORES, *scores.SCORES, "peak:P")  # every score `scores.validate_name` accepts


class Curriculum:
    name: str
    refresh_every: int | None = None
    refresh_settings: dict = {}  # num_levels, rollout_steps, score_batch, max_episodes of `refresh`'s evaluate
    observes_rollout = False

    # --- declarations: what config and the CLI know of the curriculum (docs/extending.md) -----------
    sections: tuple[str, ...] = ()  # the config sections that configure it (`config[section]`)
    # Their settings common to every env; an env's own values (`Environment.defaults[section]`) go over them.
    defaults: dict[str, dict] = {}
    score_key: str | None = None  # the config key `--score` sets (None: the curriculum has no level scores)
    accepted_scores: tuple[str, ...] = ()  # the level scores it accepts (listed by `sfl methods`)

    @classmethod
    def section_config(cls, env_cls) -> dict[str, dict]:
        """{section: settings} of a run on `env_cls`: the defaults with the env's values over them."""
        from sfl_cli.errors import SflError

        config = {}
        for section in cls.sections:
            settings = {**cls.defaults.get(section, {}), **env_cls.defaults.get(section, {})}
            if not settings:
                raise SflError(f"--method {cls.name} needs the {section!r} settings of env {env_cls.name!r}, which "
                               f"declares none (its class attribute `defaults`)")
            config[section] = settings
        return config

    @classmethod
    def validate_config(cls, config: dict) -> None:
        """Raise SflError if the settings of its sections make no sense (e.g. a negative buffer size)."""

    @classmethod
    def unsupported(cls, env_cls) -> str | None:
        """Why the curriculum cannot train on `env_cls` (an error line), or None."""
        return None

    def __init__(self, env, env_params, config: dict):
        self.env, self.env_params, self.config = env, env_params, config

    def init(self, key):
        return ()

    def refresh(self, state, key, evaluate):
        return state

    def levels_for_update(self, state, key, num_envs: int):
        raise NotImplementedError

    def takes_gradient(self, state):
        return True

    def observe(self, state, levels, stats):
        return state

    def diagnostics(self, state) -> dict:
        return {}

    def buffer(self, state):
        return None

    scoring_env_steps = 0

    def probe_levels(self, state, key, count: int):
        return self.levels_for_update(state, key, count)[0]

    def buffer_sample(self, state, key, count: int):
        return None

    def sample_levels(self, key, count: int):
        return jax.vmap(self.env.sample_level, (0, None))(jax.random.split(key, count), self.env_params)

    def sample_solvable_levels(self, key, count: int):
        """Solvable levels only, by the vectorised redraw of `sfl sample-levels --solvable-only`."""
        return generate._sampler(self.env, self.env_params, True)(key, jnp.int32(0), count)[0]
