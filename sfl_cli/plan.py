"""Planning a run from its config alone, before anything compiles: its env steps per update by the ledger's
definitions, its lr schedule's plans, its time budget and the config a `--resume` continues with."""

from __future__ import annotations

from pathlib import Path

import jax

from sfl_cli import curricula, envs
from sfl_cli.runs import parse_duration
from sfl_cli.evaluate import testsets


def env_steps_per_update(config: dict) -> int:
    return config["ppo"]["num_envs"] * config["ppo"]["num_steps"]


def schedule_plans(config: dict) -> list[tuple[int, int]]:
    """[(from_update, total_updates)]: the run's first length and each change of it at a resume
    (`ppo.lr_schedule`), from config["history"]."""
    history = config.get("history", [])
    first = history[0]["updates_before"] if history else config["ppo"]["updates"]
    return [(0, first)] + [(entry["from_update"], entry["updates_total"]) for entry in history
                           if entry["updates_total"] != entry["updates_before"]]


RESUME_OPTIONS = ("updates", "time_budget", "step_budget")


def resume_config(run_dir, updates: int | None = None, time_budget: str | None = None,
                  step_budget: int | None = None) -> dict:
    """The config `--resume` continues `run_dir` with: its own, with a new total of updates (extending the
    run, the lr anneal re-planned from the update it resumes at: `schedule_plans`) or budgets (a time budget
    of '' or a step budget of 0 removes it), and this resume appended to its `history` (with this session's versions and device:
    `provenance.environment`). Writes nothing."""
    import datetime

    from sfl_cli import config as configuration, provenance, runs
    from sfl_cli.errors import SflError

    run_dir = Path(run_dir)
    stored = runs.read_config(run_dir)
    config = configuration.fill_defaults(runs.without_environment(stored))
    status_path = run_dir / runs.STATUS
    done = runs.read_json(status_path).get("updates_done", 0) if status_path.exists() else 0
    before = config["ppo"]["updates"]
    if updates is not None:
        if updates <= done:
            raise SflError(f"--updates {updates} is not more than the {done} updates {run_dir} has done; give a total "
                           f"above {done} to extend it")
        config["ppo"]["updates"] = updates
    if time_budget is not None:
        parse_duration(time_budget)
        config["run"]["time_budget"] = time_budget
    if step_budget is not None:
        config["run"]["step_budget"] = step_budget or None  # 0 removes it
    configuration.validate(config)
    options = {name: value for name, value in (("updates", updates), ("time_budget", time_budget),
                                               ("step_budget", step_budget)) if value is not None}
    config["history"].append({"from_update": done, "updates_before": before, "updates_total": config["ppo"]["updates"],
                              "options": options, "time": datetime.datetime.now(datetime.timezone.utc).isoformat(
                                  timespec="seconds"), **provenance.environment()})
    config.update({key: stored[key] for key in runs.ENVIRONMENT if key in stored})  # the run's first session's
    return config


def cost_per_update(config: dict) -> dict:
    """Env steps per update by the ledger's definitions (`run`), from the config alone (nothing is
    compiled): train; scoring averaged over a refresh period; evaluation (test set and probe) averaged over
    their periods, at most (every episode is counted at the env's step limit; it ends sooner when it
    finishes)."""
    env = envs.make(config["env"]["name"], **config["env"]["params"])
    params = env.default_params
    curriculum = curricula.make(config["method"], env, params, config)
    every = curriculum.refresh_every
    scoring = curriculum.scoring_env_steps / every if every else 0.0
    evaluation = 0.0
    test = testsets.standard(env.name)
    if test is not None and config["eval"]["every"]:
        evaluation += len(test.names) * config["eval"]["episodes"] * test.env_params.max_steps / config["eval"]["every"]
    probe = config.get("probe", {})
    if probe.get("every"):
        state = jax.eval_shape(curriculum.init, jax.random.PRNGKey(0))
        sample = jax.eval_shape(lambda state: curriculum.buffer_sample(state, jax.random.PRNGKey(0), probe["levels"]),
                                state)
        levels = probe["levels"] + (0 if sample is None else sample[1].shape[0])
        evaluation += levels * probe["episodes"] * params.max_steps / probe["every"]
    train = env_steps_per_update(config)
    return {"train_env_steps": train, "scoring_env_steps": scoring, "eval_env_steps_at_most": evaluation,
            "total_env_steps_at_most": train + scoring + evaluation}
