"""Training configuration: published presets per (env, method), TOML files and dotted `--set` overrides.

A config is a nested dict of plain values (it is written as is to a run's `config.json`). Every key
that exists is in the preset; an override of a key that does not exist is an error naming the
closest valid keys.
"""

from __future__ import annotations

import copy
import difflib
import tomllib
from pathlib import Path
from typing import Any

from sfl_cli.errors import SflError

PRESETS = ("paper", "paper-table", "laptop", "cpu")
NULLABLE = ("ppo.chunk_steps", "probe.every", "run.step_budget")  # keys whose value may be null (`--set KEY=null`)
# ppo.anneal_on: what the linear learning-rate anneal counts. `optimizer_steps` (JaxUED's behaviour): optax's step
# count, which a robust method's no-gradient update restores with the rest of the train state, so robust PLR
# (replay 0.5) ends at about 0.5x the initial lr; `gradient_steps`: every update advances the schedule, so the
# gradient steps actually taken anneal to 0 at the last update.
ANNEAL_ON = ("optimizer_steps", "gradient_steps")
# The published PPO settings that the paper's Minigrid and JaxNav runs share (paper Appendix C: JaxUED's and the
# SFL repository's code). An env's `defaults["ppo"]` goes over them: it gives the length of its rollouts and of
# its run (`num_steps` and `updates`, None here), and whatever else it trains with.
PPO = dict(num_envs=256, num_steps=None, chunk_steps=None, updates=None, epochs=4, minibatches=4, lr=2.5e-4,
           adam_eps=1e-5, anneal_lr=True, anneal_on=ANNEAL_ON[0], clip_eps=0.04, gamma=0.99, gae_lambda=0.95,
           ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5)


def preset(env: str, method: str, name: str = "paper") -> dict[str, Any]:
    """The config of `method` on `env` under preset `name`: the published PPO settings (`PPO`) under the env's and
    the curriculum's declarations (`Environment.defaults` and `presets`, `Curriculum.sections` and `defaults`).
    `ppo.chunk_steps`: null, one PPO step per update on its `num_steps` rollout; or meta-RL (XLand): an update
    is one meta-rollout of `num_steps` steps cut into chunks of `chunk_steps`, with a PPO step per chunk (the
    policy's and the envs' state carried from chunk to chunk)."""
    from sfl_cli import curricula, envs

    env_cls = envs.env_class(env)
    method_cls = curricula.curriculum_class(method)
    if name not in PRESETS:
        raise SflError(f"unknown preset {name!r}; choose one of: {', '.join(PRESETS)}")
    reason = curricula.unsupported(env_cls, method_cls)
    if reason is not None:
        raise SflError(reason)
    missing = [section for section in ("ppo", "network") if section not in env_cls.defaults]
    ppo = {**PPO, **env_cls.defaults.get("ppo", {})}
    missing += [f"ppo.{key}" for key, value in ppo.items() if value is None and f"ppo.{key}" not in NULLABLE]
    if missing:
        raise SflError(f"env {env!r} declares no {missing[0]!r} settings (its class attribute `defaults`), so it "
                       f"cannot be trained")
    config = {
        "env": {"name": env, "params": {}},
        "method": method,
        "preset": name,
        "seed": 0,
        "seeds": 1,
        "ppo": ppo,
        "network": dict(env_cls.defaults["network"]),
        "eval": {"every": 50, "episodes": 10},
        # The probe (`train.Trainer.probe`): every `every` updates (null: eval.every), the current policy's success
        # and learnability on `levels` levels drawn as the curriculum draws them, `episodes` episodes each.
        "probe": {"every": None, "levels": 256, "episodes": 10},
        # time_budget: training wall time without compilation, over every session of the run; step_budget:
        # total_env_steps (training, scoring and evaluation env steps). Either stops the run, resumably.
        "run": {"checkpoint_every": 50, "time_budget": "", "step_budget": None},
        **copy.deepcopy(method_cls.section_config(env_cls)),
    }
    overrides = {}
    if name != "paper":
        for part in (name, *(f"{name}:{section}" for section in method_cls.sections)):
            overrides.update(env_cls.presets.get(part, {}))
    return apply_overrides(config, {k: v for k, v in overrides.items() if k.split(".")[0] in config},
                           allow_new_env_params=True)


def flatten(tree: dict, prefix: str = "", keep: tuple[str, ...] = (), keep_empty: bool = False) -> dict[str, Any]:
    """A nested mapping as dotted keys: {"ppo": {"lr": 1}} and {"ppo.lr": 1} alike -> {"ppo.lr": 1}. The
    mappings at the dotted keys in `keep` stay whole (a config's "env.params", which the env validates);
    an empty mapping is dropped, or kept as a value with `keep_empty`."""
    out = {}
    for key, value in tree.items():
        name = prefix + key
        if isinstance(value, dict) and name not in keep and (value or not keep_empty):
            out.update(flatten(value, f"{name}.", keep, keep_empty))
        else:
            out[name] = value
    return out


def _parse(text: str, default: Any, key: str):
    if key in NULLABLE and isinstance(text, str):
        if text.lower() in ("null", "none", ""):
            return None
        try:
            number = float(text)  # 1e9 reads as 1000000000
            if number != int(number):
                raise ValueError
            return int(number)
        except (ValueError, OverflowError):
            raise SflError(f"--set {key}={text!r}: expected an int or null")
    if not isinstance(text, str) or isinstance(default, str):
        return text
    try:
        if isinstance(default, bool):
            if text.lower() in ("true", "1", "yes"):
                return True
            if text.lower() in ("false", "0", "no"):
                return False
            raise ValueError
        if isinstance(default, int):
            return int(text)
        if isinstance(default, float):
            return float(text)
    except ValueError:
        raise SflError(f"--set {key}={text!r}: expected a {type(default).__name__}")
    return text


def apply_overrides(config: dict, overrides: dict[str, Any], allow_new_env_params: bool = True) -> dict:
    """A copy of `config` with dotted-key overrides applied. `env.params.KEY` passes env parameters
    through (the env validates them); any other key must exist."""
    config = copy.deepcopy(config)
    valid = flatten(config, keep=("env.params",))
    for key, value in overrides.items():
        if key.startswith("env.params.") and allow_new_env_params:
            config["env"]["params"][key[len("env.params."):]] = value
            continue
        if key not in valid:
            close = difflib.get_close_matches(key, list(valid), n=3, cutoff=0.5)
            hint = f"; did you mean {', '.join(close)}?" if close else f"; valid keys: {', '.join(sorted(valid))}"
            raise SflError(f"unknown config key {key!r}{hint}")
        node = config
        *parents, leaf = key.split(".")
        for part in parents:
            node = node[part]
        node[leaf] = _parse(value, valid[key], key)
    return config


def load_toml(path) -> dict[str, Any]:
    """A TOML file as dotted overrides (tables nest: [ppo] lr = 1e-4 is ppo.lr)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise SflError(f"config file {path} does not exist")
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise SflError(f"config file {path} is not valid TOML: {error}")
    return flatten(data, keep=("env.params",))


def resolve(env: str, method: str, preset_name: str = "paper", config_file=None,
            overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Preset, then the TOML file, then `--set` overrides; validated against the env."""
    from sfl_cli import envs

    config = preset(env, method, preset_name)
    if config_file is not None:
        config = apply_overrides(config, load_toml(config_file))
    config = apply_overrides(config, overrides or {})
    envs.make(env, **config["env"]["params"])  # validates env params
    if config["probe"]["every"] is None:
        config["probe"]["every"] = config["eval"]["every"]
    validate(config)
    return config


def fill_defaults(config: dict) -> dict:
    """A config read from a run written before a key existed, with that key's behaviour of the time
    (no probe, no step budget, the optimizer-step anneal, no resume history)."""
    config = copy.deepcopy(config)
    config["ppo"].setdefault("anneal_on", ANNEAL_ON[0])
    config.setdefault("probe", {"every": 0, "levels": 256, "episodes": 10})
    config["run"].setdefault("step_budget", None)
    config.setdefault("history", [])
    return config


def validate(config: dict) -> None:
    ppo = config["ppo"]
    for key in ("num_envs", "num_steps", "updates", "epochs", "minibatches"):
        if ppo[key] < 1:
            raise SflError(f"ppo.{key} must be at least 1, got {ppo[key]}")
    chunk = ppo.get("chunk_steps")
    if chunk is not None and (chunk < 1 or ppo["num_steps"] % chunk):
        raise SflError(f"ppo.chunk_steps ({chunk}) must be a positive divisor of ppo.num_steps ({ppo['num_steps']}), "
                       f"or null")
    if config["seeds"] < 1:
        raise SflError(f"seeds must be at least 1, got {config['seeds']}")
    if ppo.get("anneal_on", ANNEAL_ON[0]) not in ANNEAL_ON:
        raise SflError(f"ppo.anneal_on must be one of {', '.join(ANNEAL_ON)}, got {ppo['anneal_on']!r}")
    probe = config.get("probe")
    if probe is not None:
        for key in ("levels", "episodes"):
            if probe[key] < 1:
                raise SflError(f"probe.{key} must be at least 1, got {probe[key]}")
        if probe["every"] is not None and probe["every"] < 0:
            raise SflError(f"probe.every must be 0 (off) or positive, got {probe['every']}")
    budget = config["run"].get("step_budget")
    if budget is not None and budget < 1:
        raise SflError(f"run.step_budget must be a positive number of env steps (or null), got {budget}")
    from sfl_cli import curricula

    curricula.curriculum_class(config["method"]).validate_config(config)


def score_key(method: str) -> str:
    """The config key `--score` sets for `method` (its curriculum's `score_key`)."""
    from sfl_cli import curricula

    key = curricula.curriculum_class(method).score_key
    if key is None:
        scored = [name for name in curricula.names() if curricula.curriculum_class(name).score_key is not None]
        raise SflError(f"--score does not apply to --method {method} (it has no level scores); "
                       f"use it with {', '.join(scored)}")
    return key
