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

ENVS = ("minigrid", "jaxnav", "jaxnav-multi", "xland")
METHODS = ("dr", "sfl", "plr", "robust-plr", "accel", "robust-accel", "perfect-regret")
PLR_METHODS = ("plr", "robust-plr", "accel", "robust-accel")  # configured by the `plr` section
ACCEL_METHODS = ("accel", "robust-accel")  # ... and the `accel` section
SFL_METHODS = ("sfl", "perfect-regret")  # configured by the `sfl` section
PRESETS = ("paper", "paper-table", "cpu")
# XLand (SPEC §2, §3.3): ACCEL has no ruleset editor, Perfect Regret no solvability check; the paper trains these.
XLAND_METHODS = ("dr", "plr", "sfl")
NULLABLE = ("ppo.chunk_steps", "probe.every", "run.step_budget")  # keys whose value may be null (`--set KEY=null`)
ANNEAL_ON = ("optimizer_steps", "gradient_steps")

# SPEC §4 (published settings). `chunk_steps`: null, one PPO step per update on its `num_steps` rollout; or
# meta-RL (XLand): an update is one meta-rollout of `num_steps` steps cut into chunks of `chunk_steps`, with a
# PPO step per chunk (the policy's and the envs' state carried from chunk to chunk).
PPO = {
    "minigrid": dict(num_envs=256, num_steps=256, chunk_steps=None, updates=4500, epochs=4, minibatches=4, lr=2.5e-4,
                     adam_eps=1e-5, anneal_lr=True, anneal_on="optimizer_steps", clip_eps=0.04, gamma=0.99, gae_lambda=0.95,
                     ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5),
    "jaxnav": dict(num_envs=256, num_steps=512, chunk_steps=None, updates=2250, epochs=4, minibatches=4, lr=2.5e-4,
                   adam_eps=1e-5, anneal_lr=True, anneal_on="optimizer_steps", clip_eps=0.04, gamma=0.99, gae_lambda=0.95,
                   ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5),
    # anneal_on: what the linear learning-rate anneal counts. `optimizer_steps` (JaxUED's behaviour): optax's step
    # count, which a robust method's no-gradient update restores with the rest of the train state, so robust PLR
    # (replay 0.5) ends at about 0.5x the initial lr; `gradient_steps`: every update advances the schedule, so the
    # gradient steps actually taken anneal to 0 at the last update.
    # 298 meta-updates of 8192 envs × 4096 steps, each 128 PPO steps of 1 epoch × 16 minibatches on 32 steps.
    "xland": dict(num_envs=8192, num_steps=4096, chunk_steps=32, updates=298, epochs=1, minibatches=16, lr=1e-3,
                  adam_eps=1e-8, anneal_lr=True, anneal_on="optimizer_steps", clip_eps=0.2, gamma=0.99, gae_lambda=0.95,
                  ent_coef=0.01, vf_coef=0.5, max_grad_norm=0.5),
}
PPO["jaxnav-multi"] = {**PPO["jaxnav"], "updates": 22850}
NETWORK = {
    "minigrid": dict(conv_features=16, dir_features=5, lstm_size=256, head_size=32),
    "jaxnav": dict(hidden_size=512, gru_size=512, head_size=512),
    "xland": dict(embed_size=16, gru_size=1024, head_size=256),  # the paper's table: [16, 256] dense, 1024 hidden
}
NETWORK["jaxnav-multi"] = NETWORK["jaxnav"]
# SPEC §1, the published SFL settings; `score_batch` levels are rolled out at once during collection.
SFL = {
    "minigrid": dict(num_levels=25000, rollout_steps=2000, refresh_every=100, buffer_size=1000, buffer_fraction=0.5,
                     max_episodes=10, score="learnability", sample_order="uniform", score_batch=5000),
    "jaxnav": dict(num_levels=5000, rollout_steps=1000, refresh_every=50, buffer_size=100, buffer_fraction=0.5,
                   max_episodes=10, score="learnability", sample_order="uniform", score_batch=5000),
}
SFL["jaxnav-multi"] = SFL["jaxnav"]
# XLand: L = 10 episode limits (10 × 507), refreshed every meta-update, every env trained on the buffer (ρ = 1).
SFL["xland"] = dict(num_levels=40000, rollout_steps=5070, refresh_every=1, buffer_size=8192, buffer_fraction=1.0,
                    max_episodes=10, score="learnability", sample_order="uniform", score_batch=8000)
# SPEC §2, the published PLR/ACCEL baseline settings (the same for every env).
PLR = dict(capacity=4000, replay_prob=0.5, staleness_coeff=0.3, minimum_fill_ratio=1.0, prioritization="topk",
           temperature=1.0, topk_k=1, duplicate_check=False, score="maxmc")
# XLand's PLR: the paper's table (no other published setting), rank prioritisation.
PLR_ENV = {"xland": dict(capacity=40000, replay_prob=0.95, prioritization="rank", temperature=1.0)}
ACCEL = {"minigrid": dict(num_edits=20), "jaxnav": dict(num_edits=20), "jaxnav-multi": dict(num_edits=20)}
# Where the paper's table ("Learning Hyperparameters"; tests/test_presets.py transcribes it) differs from the
# published code. A blank cell of the table repeats the cell to its left: Minigrid's PPO is JaxNav's (lr 2.4e-4).
PAPER_TABLE = {
    "jaxnav": {"ppo.lr": 2.4e-4, "sfl.rollout_steps": 2000, "sfl.buffer_fraction": 1.0,
               "plr.capacity": 1000, "plr.topk_k": 32, "accel.num_edits": 5},
    "minigrid": {"ppo.lr": 2.4e-4, "plr.capacity": 8000, "plr.prioritization": "rank", "plr.temperature": 1.0},
    "xland": {"sfl.refresh_every": 4},  # PPO and PLR: as published
}
PAPER_TABLE["jaxnav-multi"] = PAPER_TABLE["jaxnav"]
# The table lists ACCEL's level buffer apart from PLR's: JaxNav 8000 levels, rank, β 1.0 (Minigrid: as its PLR).
PAPER_TABLE_ACCEL = {env: {"plr.capacity": 8000, "plr.prioritization": "rank", "plr.temperature": 1.0}
                     for env in ("jaxnav", "jaxnav-multi")}
# Not the paper's setting: small enough to run on a 2-core CPU in minutes, on easier levels (Minigrid 25
# walls, JaxNav fill 0.3 as in the paper's easy-level analysis), with a larger step size (JaxNav: lr 1e-3,
# clip 0.2) so that learning shows within the run. SFL's rollouts stay several episode limits long (JaxNav
# 2000 steps for a 500-step limit, as the paper's table): from one episode per level p is 0 or 1 and
# every learnability is 0.
CPU = {
    "minigrid": {"env.params.n_walls": 25, "ppo.num_envs": 32, "ppo.num_steps": 128, "ppo.updates": 60,
                 "network.lstm_size": 64, "sfl.num_levels": 256, "sfl.rollout_steps": 1000, "sfl.refresh_every": 10,
                 "sfl.buffer_size": 64, "sfl.score_batch": 256, "plr.capacity": 256, "eval.every": 10},
    "jaxnav": {"env.params.fill": 0.3, "ppo.num_envs": 32, "ppo.num_steps": 256, "ppo.updates": 400,
               "ppo.lr": 1e-3, "ppo.clip_eps": 0.2, "network.hidden_size": 64, "network.gru_size": 64,
               "network.head_size": 64, "sfl.num_levels": 256, "sfl.rollout_steps": 2000, "sfl.refresh_every": 25,
               "sfl.buffer_size": 32, "sfl.score_batch": 256, "plr.capacity": 256, "eval.every": 25},
}
# The probe at cpu scale: 64 levels (the published 256 would cost several times the training steps here).
CPU["minigrid"].update({"probe.levels": 64, "probe.every": 20})
CPU["jaxnav"].update({"probe.levels": 64, "probe.every": 100})
CPU["jaxnav-multi"] = {**CPU["jaxnav"], "ppo.num_envs": 16}
# XLand: meta-rollouts of 512 steps (one episode limit, so PLR scores every ruleset) in 16 chunks of 32; SFL
# scores 256 rulesets over two episode limits every 2 meta-updates.
CPU["xland"] = {"ppo.num_envs": 64, "ppo.num_steps": 512, "ppo.chunk_steps": 32, "ppo.updates": 30,
                "ppo.minibatches": 4, "network.gru_size": 64, "network.head_size": 64, "sfl.num_levels": 256,
                "sfl.rollout_steps": 1014, "sfl.refresh_every": 2, "sfl.buffer_size": 64, "sfl.score_batch": 256,
                "plr.capacity": 256}
CPU["xland"].update({"probe.levels": 64, "probe.every": 10})
# PLR scores a level only from completed episodes (SPEC §2): like the published num_steps, the cpu
# rollouts of the PLR methods cover a whole episode limit, so every new level gets a score.
CPU_PLR = {"minigrid": {"ppo.num_steps": 256}, "jaxnav": {"ppo.num_steps": 512},
           "jaxnav-multi": {"ppo.num_steps": 512}}


def preset(env: str, method: str, name: str = "paper") -> dict[str, Any]:
    if env not in ENVS:
        raise SflError(f"unknown env {env!r} for training; choose one of: {', '.join(ENVS)}")
    if method not in METHODS:
        raise SflError(f"unknown method {method!r}; choose one of: {', '.join(METHODS)}")
    if name not in PRESETS:
        raise SflError(f"unknown preset {name!r}; choose one of: {', '.join(PRESETS)}")
    if env == "xland" and method not in XLAND_METHODS:
        why = {"accel": "rulesets have no editor", "robust-accel": "rulesets have no editor",
               "perfect-regret": "XLand has no solvability check"}.get(method, "the paper trains dr, plr and sfl")
        raise SflError(f"--method {method} is not available for xland ({why}); use {', '.join(XLAND_METHODS)}")
    config = {
        "env": {"name": env, "params": {}},
        "method": method,
        "preset": name,
        "seed": 0,
        "seeds": 1,
        "ppo": dict(PPO[env]),
        "network": dict(NETWORK[env]),
        "eval": {"every": 50, "episodes": 10},
        # The probe (`train.Trainer.probe`): every `every` updates (null: eval.every), the current policy's success
        # and learnability on `levels` levels drawn as the curriculum draws them, `episodes` episodes each.
        "probe": {"every": None, "levels": 256, "episodes": 10},
        # time_budget: training wall time without compilation, over every session of the run; step_budget:
        # total_env_steps (training, scoring and evaluation env steps). Either stops the run, resumably.
        "run": {"checkpoint_every": 50, "time_budget": "", "step_budget": None},
    }
    if method in SFL_METHODS:
        config["sfl"] = dict(SFL[env], **({"score": "perfect_regret"} if method == "perfect-regret" else {}))
    if method in PLR_METHODS:
        config["plr"] = {**PLR, **PLR_ENV.get(env, {})}
    if method in ACCEL_METHODS:
        if env not in ACCEL:
            raise SflError(f"{method} needs a level mutator; env {env!r} has none (use plr or robust-plr)")
        config["accel"] = dict(ACCEL[env])
    cpu = {**CPU[env], **(CPU_PLR.get(env, {}) if method in PLR_METHODS else {})}
    table = {**PAPER_TABLE[env], **(PAPER_TABLE_ACCEL.get(env, {}) if method in ACCEL_METHODS else {})}
    overrides = {"paper": {}, "paper-table": table, "cpu": cpu}[name]
    return apply_overrides(config, {k: v for k, v in overrides.items() if k.split(".")[0] in config},
                           allow_new_env_params=True)


def _flatten(tree: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict) and not (prefix + key == "env.params"):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[prefix + key] = value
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
    valid = _flatten(config)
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
    return _flatten(data)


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
    if "sfl" in config:
        sfl = config["sfl"]
        if not 0 <= sfl["buffer_fraction"] <= 1:
            raise SflError(f"sfl.buffer_fraction must be in [0, 1], got {sfl['buffer_fraction']}")
        if not 1 <= sfl["buffer_size"] <= sfl["num_levels"]:
            raise SflError(f"sfl.buffer_size must be in [1, sfl.num_levels={sfl['num_levels']}], got {sfl['buffer_size']}")
        if sfl["num_levels"] % min(sfl["score_batch"], sfl["num_levels"]):
            raise SflError(f"sfl.num_levels ({sfl['num_levels']}) must be a multiple of sfl.score_batch ({sfl['score_batch']})")
        from sfl_cli.curricula import scores

        scores.validate_name(sfl["score"])
        if sfl["sample_order"] not in ("uniform", "ordered"):
            raise SflError(f"sfl.sample_order must be 'uniform' or 'ordered', got {sfl['sample_order']!r}")
    if "plr" in config:
        _validate_plr(config["plr"])
    if "accel" in config and config["accel"]["num_edits"] < 1:
        raise SflError(f"accel.num_edits must be at least 1, got {config['accel']['num_edits']}")


def _validate_plr(plr: dict) -> None:
    from sfl_cli.curricula import buffer, scores

    if plr["capacity"] < 1:
        raise SflError(f"plr.capacity must be at least 1, got {plr['capacity']}")
    for key in ("replay_prob", "staleness_coeff", "minimum_fill_ratio"):
        if not 0 <= plr[key] <= 1:
            raise SflError(f"plr.{key} must be in [0, 1], got {plr[key]}")
    if plr["prioritization"] not in buffer.PRIORITIZATIONS:
        raise SflError(f"plr.prioritization must be one of {', '.join(buffer.PRIORITIZATIONS)}, "
                       f"got {plr['prioritization']!r}")
    if plr["temperature"] <= 0:
        raise SflError(f"plr.temperature must be positive, got {plr['temperature']}")
    if plr["topk_k"] < 1:
        raise SflError(f"plr.topk_k must be at least 1, got {plr['topk_k']}")
    scores.validate_name(plr["score"])


def score_key(method: str) -> str:
    """The config key `--score` sets for `method`."""
    if method not in METHODS:
        raise SflError(f"unknown method {method!r}; choose one of: {', '.join(METHODS)}")
    if method in PLR_METHODS:
        return "plr.score"
    if method in SFL_METHODS:
        return "sfl.score"
    raise SflError(f"--score does not apply to --method {method} (it has no level scores); "
                   f"use it with {', '.join(SFL_METHODS + PLR_METHODS)}")
