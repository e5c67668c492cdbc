"""The host loop: `run` drives the one Trainer (`train.py`) over a run directory. It times each phase,
keeps the compute ledger, stops at the budgets, evaluates on the hand-designed test set and the probe,
logs, checkpoints and resumes, and writes the curricula's final buffers."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from sfl_cli import distributed, levelsets
from sfl_cli import ledger as compute
from sfl_cli.plan import env_steps_per_update
from sfl_cli.runs import parse_duration
from sfl_cli.stopping import GracefulStop
from sfl_cli.train import seed_keys, trainer_for


def run(config: dict, run_dir, resume: bool = False, on_update=None, log=print) -> dict:
    """Train (or continue) the run in `run_dir`; returns its final status.

    While it trains, host 0 holds the run directory's writer lock (`runs.writing`; RunLocked if another
    process holds it). SIGTERM or SIGINT stops it at the next update boundary (`stopping.GracefulStop`):
    it checkpoints and returns the state "interrupted" with the signal's name (`stopping.exit_code`);
    `resume` goes on from there as if nothing had happened. A budget stop ends in "stopped", the last update
    in "finished".

    The compute ledger: every metrics row (per update and seed) carries the cumulative `train_env_steps`
    (the rollouts PPO trains on, a robust method's withheld ones too), `scoring_env_steps` (rolled only to
    score or select levels: SFL's collection), `eval_env_steps` (the test set and the probe), their sum
    `total_env_steps`, `wall_seconds` (training wall time without compilation, over every session of
    the run) and `compile_seconds`; `env_steps` is `train_env_steps` (its name before the ledger).
    `run.time_budget` counts `wall_seconds`, `run.step_budget` the largest seed's `total_env_steps`.

    `on_update(update, total, row)` is called after every update (progress bars); `log(text)` gets
    the few lines worth telling a person (time estimate, checkpoints). The trackers of config["trackers"]
    (`trackers.settings`; absent: none) get every seed's row of every update as it is made."""
    import contextlib

    from sfl_cli import runs

    lock = runs.writing(run_dir, log) if distributed.is_writer() else contextlib.nullcontext()
    with lock, GracefulStop() as stopper:
        return _run(config, Path(run_dir), resume, on_update, log, stopper)


def _run(config: dict, run_dir: Path, resume: bool, on_update, log, stopper: GracefulStop) -> dict:
    import time

    from sfl_cli import runs, trackers

    trainer = trainer_for(config)
    seeds = [config["seed"] + i for i in range(config["seeds"])]
    seed_array = jnp.array(seeds, jnp.int32)
    states = trainer.init(seed_keys(config))
    update, rows, saved_ledger = 0, [], None
    if resume:
        states, update, saved_ledger = runs.load_checkpoint(run_dir, jax.device_get(states))
    states = distributed.shard_seeds(states)
    if resume:
        rows = [row for row in runs.read_metrics(run_dir) if row["update"] < update]
        log(f"resuming {run_dir} at update {update}")
    steps = env_steps_per_update(config)
    every = trainer.curriculum.refresh_every
    ledger = compute.Ledger.restore(saved_ledger, len(seeds), update, steps, every, trainer.curriculum.scoring_env_steps)
    total = config["ppo"]["updates"]
    budget = parse_duration(config["run"]["time_budget"])
    step_budget = config["run"].get("step_budget")
    eval_every, checkpoint_every = config["eval"]["every"], config["run"]["checkpoint_every"]
    probe_every = config.get("probe", {}).get("every") or 0
    status = {"updates_done": update, "updates_total": total, "state": "running",
              "devices": [str(device) for device in jax.devices()], "sharding": distributed.sharding_mode(config)}
    tracking = trackers.open_runs(config.get("trackers") if distributed.is_writer() else None, config, run_dir, seeds)

    # A budget stops the run at the update boundary nearest it: the coming update's env steps and seconds (its
    # refresh, test set and probe included, as last measured) decide whether it is made, so that a long update
    # (SFL's refresh: a minute, or most of a step budget) takes the run no further past a budget, on average,
    # than it leaves it short of one. status.json's `budgets_met` names the budgets a stop met (reached, or
    # nearer than the next boundary); a resume with the same budget keeps it met.
    previous = runs.read_json(run_dir / runs.STATUS) if resume and (run_dir / runs.STATUS).exists() else {}
    unchanged = {"steps": previous.get("step_budget") == step_budget,
                 "time": previous.get("time_budget") == (config["run"]["time_budget"] or None)}
    met_before = {kind for kind in runs.budgets_met(previous) if unchanged[kind]}
    # the last measured seconds of each part of an update, and env steps of its test set and probe
    last_seconds = {"update": 0.0, "refresh": 0.0, "eval": 0.0, "probe": 0.0}
    last_steps = {"refresh": trainer.curriculum.scoring_env_steps, "eval": 0, "probe": 0}

    def due(update: int) -> list[str]:
        """What update `update` does besides its PPO step: a refresh before it, the test set and the probe after."""
        return [part for part, doing in (
            ("refresh", bool(every) and update % every == 0),
            ("eval", bool(eval_every) and trainer.test_set is not None and (update + 1) % eval_every == 0),
            ("probe", bool(probe_every) and (update + 1) % probe_every == 0)) if doing]

    def budgets_met() -> list[str]:
        coming = due(update)
        coming_steps = steps + sum(last_steps[part] for part in coming)
        coming_seconds = last_seconds["update"] + sum(last_seconds[part] for part in coming)
        met = set(met_before)
        if step_budget is not None and ledger.largest()["total_env_steps"] + coming_steps / 2 >= step_budget:
            met.add("steps")
        if budget is not None and ledger.wall_seconds + coming_seconds / 2 >= budget:
            met.add("time")
        return sorted(met)

    def save(state_name: str, met: list[str] | None = None):
        ledger.tick()
        status.update(updates_done=update, state=state_name, **ledger.largest(),
                      elapsed_seconds=ledger.wall_seconds + ledger.compile_seconds,
                      time_budget=config["run"]["time_budget"] or None, step_budget=step_budget,
                      budgets_met=met or [])
        host_states = distributed.to_host(states)  # every host takes part; host 0 writes
        if not distributed.is_writer():
            return
        # In this order, so that a kill between two writes leaves a run that resumes exactly: the metrics
        # first (a resume keeps the rows before the checkpoint's update), then the checkpoint, the params
        # (readers of an unfinished run take them from the checkpoint) and the status last.
        runs.write_metrics(run_dir, rows)
        runs.save_checkpoint(run_dir, host_states, update, ledger.saved())
        for index, seed in enumerate(seeds):
            runs.save_params(run_dir, seed, jax.tree.map(lambda x: x[index], host_states.train_state.params))
        runs.write_json(run_dir / runs.STATUS, status)

    def out_of_budget() -> bool:
        return bool(budgets_met())

    def interrupted() -> bool:
        return distributed.any_host(stopper.requested())

    # Only a resumed run can be out of budget here: nothing of this session counted yet.
    stop = distributed.agree(out_of_budget()) or interrupted()
    while update < total and not stop:
        timings, doing = {"time_refresh": 0.0}, due(update)
        if "refresh" in doing:
            tick = time.perf_counter()
            states = jax.block_until_ready(trainer.refresh(states))
            timings["time_refresh"] = last_seconds["refresh"] = time.perf_counter() - tick
            ledger.scoring_env_steps += trainer.curriculum.scoring_env_steps
        tick = time.perf_counter()
        states, metrics = jax.block_until_ready(trainer.update(states))
        timings["time_update"] = last_seconds["update"] = time.perf_counter() - tick
        ledger.train_env_steps += steps
        metrics = distributed.to_host(metrics)
        test = None
        if "eval" in doing:
            tick = time.perf_counter()
            test, test_return, test_steps = distributed.to_host(trainer.evaluate_test_set(states, seed_array))
            ledger.eval_env_steps += np.asarray(test_steps, np.int64)
            timings["time_eval"] = last_seconds["eval"] = time.perf_counter() - tick
            last_steps["eval"] = int(np.max(test_steps))
        if "probe" in doing:
            tick = time.perf_counter()
            probed, probe_steps = distributed.to_host(trainer.probe(states, seed_array, jnp.int32(update)))
            metrics = {**metrics, **probed}
            ledger.eval_env_steps += np.asarray(probe_steps, np.int64)
            timings["time_probe"] = last_seconds["probe"] = time.perf_counter() - tick
            last_steps["probe"] = int(np.max(probe_steps))
        ledger.tick()
        for index, seed in enumerate(seeds):
            row = {"update": update, "seed": seed, "env_steps": ledger.train_env_steps, **ledger.counters(index),
                   **{name: float(value[index]) for name, value in metrics.items()}, **timings,
                   "steps_per_second": steps * len(seeds) / (timings["time_update"] + timings["time_refresh"])}
            if test is not None:
                row["test_success"] = float(test[index].mean())
                row["test_return"] = float(test_return[index].mean())
                row.update({f"test_success/{name}": float(v) for name, v in zip(trainer.test_set.names, test[index])})
            rows.append(row)
        tracking.log_rows(rows[-len(seeds):])
        update += 1
        if update == 2 and config["preset"] != "cpu" and jax.default_backend() == "cpu":
            per_update = timings["time_update"] + (timings["time_refresh"] / every if every else 0)
            log(f"at the measured {per_update:.1f} s per update, {total} updates will take about "
                f"{per_update * total / 3600:.1f} h on this CPU (try --preset cpu)")
        if on_update is not None:
            on_update(update, total, rows[-len(seeds)])
        stop = distributed.agree(out_of_budget()) or interrupted()
        if update % checkpoint_every == 0 and update < total and not stop:
            save("running")
    met = budgets_met()
    finished, budget_spent = update >= total, distributed.agree(bool(met))
    if finished:
        state, met = "finished", []
    elif budget_spent:
        state = "stopped"
        spent = (f"{ledger.wall_seconds:.0f} s of training wall time" if "time" in met
                 else f"{ledger.largest()['total_env_steps']:,} env steps")
        log(f"budget reached ({spent}, the update boundary nearest it) after {update} of {total} updates; "
            f"continue with --resume")
    else:
        state = "interrupted"
        status["signal"] = stopper.signal or "on another host"
        log(f"{status['signal']}: stopped after {update} of {total} updates with a checkpoint; continue with "
            f"`sfl train --resume {run_dir}`")
    save(state, met if state == "stopped" else None)
    tracking.close()
    host_curricula = distributed.to_host(states.curriculum)
    for index, seed in enumerate(seeds if distributed.is_writer() else []):
        buffer = trainer.curriculum.buffer(jax.tree.map(lambda x: x[index], host_curricula))
        if buffer is not None:
            levels, columns = buffer
            levelsets.write(run_dir / f"buffer-seed-{seed}.parquet", trainer.env.name, levels,
                            params=trainer.env_params, extra_columns=columns,
                            generator={"kind": "curriculum-buffer", "method": config["method"], "update": update})
    return status
