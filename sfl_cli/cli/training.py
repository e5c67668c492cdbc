"""sfl train."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer
from rich.progress import BarColumn, TextColumn

from sfl_cli.cli.common import app, parse_sets, print_json, print_run, progress_bar, stderr
from sfl_cli.errors import SflError

TRACKERS_HELP = ("one tracker run per seed (repeatable): wandb (offline unless WANDB_MODE is set, `wandb sync` uploads "
                 "it; files in RUN/wandb) or tensorboard (RUN/tensorboard/seed-S). Needs its extra: pip install "
                 "\"sfl-cli[wandb]\" or \"sfl-cli[tensorboard]\".")
PROJECT_HELP = "wandb project (default sfl)."
GROUP_HELP = "wandb group of the seeds' runs (default the run directory's name; each seed's run is RUN/seed-S)."


RUN_DEFINING = {"--env": "env", "--method": "method", "--score": "score", "--preset": "preset", "--seeds": "seeds",
                "--seed": "seed", "--config": "config_file", "--set": "sets"}


@app.command()
def train(
    env: Optional[str] = typer.Option(None, "--env", help="minigrid, jaxnav, jaxnav-multi or xland (meta-RL on "
                                      "XLand-Minigrid rulesets: dr, plr or sfl), or an installed plug-in's (`sfl envs`)."),
    method: Optional[str] = typer.Option(None, "--method", help="Curriculum (default sfl): sfl, dr (domain "
                                         "randomisation), plr, robust-plr, accel, robust-accel, or perfect-regret (the "
                                         "oracle: SFL with score 1-p on solvable levels only), or an installed plug-in's (`sfl methods`)."),
    score: Optional[str] = typer.Option(None, "--score", help="Level score. plr, robust-plr, accel, robust-accel: "
                                        "maxmc (default), pvl, l1, learnability, peak:P (0<P<1), uniform, linear0, "
                                        "linear1. sfl: learnability (default), maxmc, pvl, l1, peak:P, uniform, "
                                        "linear0, linear1, perfect_regret (1-p; the perfect-regret default)."),
    preset: Optional[str] = typer.Option(None, "--preset", help="paper (default: the published settings), "
                                         "paper-table (the paper's table where it differs), or cpu (small, learns on "
                                         "a laptop CPU; not the paper's)."),
    seeds: Optional[int] = typer.Option(None, "--seeds", help="Seeds trained together in one compiled program "
                                        "(default 1)."),
    seed: Optional[int] = typer.Option(None, "--seed", help="First seed (default 0); seed i of the run is SEED + i."),
    config_file: Optional[Path] = typer.Option(None, "--config", help="TOML file of overrides ([ppo] lr = 1e-4)."),
    sets: List[str] = typer.Option([], "--set", help="Override a config key, dotted: --set ppo.lr=1e-4, "
                                   "--set sfl.buffer_size=500, --set env.params.n_walls=30 (repeatable)."),
    updates: Optional[int] = typer.Option(None, "--updates", help="Number of PPO updates (overrides the preset); "
                                          "for xland, of meta-updates (each one PPO step per ppo.chunk_steps). With "
                                          "--resume: the run's new total, above the updates done (extends a finished "
                                          "run; the lr anneal goes on from its current value to 0 at the new total)."),
    time_budget: Optional[str] = typer.Option(None, "--time-budget", help="Stop cleanly at the update boundary "
                                              "nearest this much training (e.g. 30m, 2h): wall time without "
                                              "compilation, summed over every session of the run (wall_seconds); "
                                              "resumable."),
    step_budget: Optional[float] = typer.Option(None, "--step-budget", metavar="N", help="Stop cleanly at the update boundary "
                                                "nearest N total_env_steps (training, scoring and evaluation env "
                                                "steps; e.g. 5e7): the compute-matched comparison; "
                                                "resumable. With --resume, 0 removes the run's step budget (and "
                                                "--time-budget '' its time budget)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Run directory (default runs/ENV-METHOD-TIMESTAMP)."),
    resume: Optional[Path] = typer.Option(None, "--resume", help="Continue the run in this directory (after "
                                          "SIGTERM/SIGINT, a kill, a budget stop, or to extend it with --updates), "
                                          "exactly as if it had not stopped; refused (exit 75) while another process "
                                          "trains it. Only --updates, "
                                          "--time-budget and --step-budget may change; options that change what "
                                          "the run is are refused."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Resolve and validate everything, print the resolved "
                                 "config, the env steps per update by the ledger's definitions (train, "
                                 "scoring and at most eval, averaged over their periods) and an estimate of the "
                                 "device memory the run needs (from shapes alone); write and compile nothing."),
    as_json: bool = typer.Option(False, "--json", help="Print the final status as JSON on stdout (with --dry-run: "
                                 "{config, cost_per_update, device_memory} (bytes)), with `warnings`: the lines "
                                 "warned on stderr (with --resume: the run was started with other versions of "
                                 "sfl, jax, jaxlib, flax or optax than those installed)."),
    log: List[str] = typer.Option([], "--log", metavar="TRACKER", help="Log every metrics row to a tracker, " +
                                  TRACKERS_HELP + " Recorded in the run's config: --resume logs on to the same "
                                  "trackers (and refuses --log; replay a run into another tracker with `sfl export`)."),
    log_project: Optional[str] = typer.Option(None, "--log-project", help=PROJECT_HELP),
    log_group: Optional[str] = typer.Option(None, "--log-group", help=GROUP_HELP),
    multi_host: bool = typer.Option(False, "--distributed", help="Join a multi-host run (jax.distributed): run the "
                                    "same command on every host, with --out on a shared filesystem. The coordinator "
                                    "is found on SLURM, Open MPI, Kubernetes and Cloud TPU; elsewhere set "
                                    "JAX_COORDINATOR_ADDRESS=HOST:PORT, SFL_NUM_PROCESSES and SFL_PROCESS_ID."),
):
    """Train PPO on a curriculum; writes a run directory that every evaluation command reads.

    One process trains a run directory at a time (a second is refused, exit code 75). SIGTERM or SIGINT
    stops it at the next update with a checkpoint: status.json says "interrupted", the exit code is 128 +
    the signal (143, 130) and `--resume` goes on exactly; a second signal ends it at once (docs/runs.md)."""
    import contextlib
    import time

    from sfl_cli import config as configuration
    from sfl_cli import distributed, memory, plan, runs, stopping, trackers

    warnings = []  # the lines warned on stderr, for --json
    lowest = 0 if resume is not None else 1  # resuming, 0 removes the budget
    if step_budget is not None and not (step_budget >= lowest and float(step_budget).is_integer()):
        raise SflError(f"--step-budget must be a positive whole number of env steps, got {step_budget:g}"
                       + ("" if resume is None else " (or 0 to remove the run's step budget)"))
    step_budget = None if step_budget is None else int(step_budget)
    if multi_host and not dry_run:
        if out is None and resume is None:
            raise SflError("--distributed needs --out DIR (or --resume DIR) on a filesystem every host shares")
        distributed.initialize()
    if resume is not None:
        tracker_options = {"--log": log or None, "--log-project": log_project, "--log-group": log_group}
        changed = [option for option, value in tracker_options.items() if value is not None]
        if changed:
            raise SflError(f"--resume logs on to the trackers {resume} was started with; {changed[0]} cannot change "
                           f"them (replay the run into another tracker with `sfl export {resume} --to TRACKER`)")
        given = {"--env": env, "--method": method, "--score": score, "--preset": preset, "--seeds": seeds,
                 "--seed": seed, "--config": config_file, "--set": sets or None, "--out": out}
        refused = [option for option, value in given.items() if value is not None]
        if refused:
            raise SflError(f"--resume continues {resume} as it was configured; {refused[0]} would change what the run "
                           f"is (only --updates, --time-budget and --step-budget may change); start a new run instead")
        config = plan.resume_config(resume, updates, time_budget, step_budget)
        trackers.require(config.get("trackers", {}).get("backends", []))
        run_dir = resume
        mismatch = runs.version_warning([resume])
        if mismatch is not None:
            stderr.print(mismatch, highlight=False, markup=False, soft_wrap=True)
            warnings.append(mismatch)
    else:
        if env is None:
            raise SflError("give --env (minigrid, jaxnav, jaxnav-multi or xland), or --resume RUN_DIR")
        method = method or "sfl"
        overrides = parse_sets(sets)
        overrides.update({"seeds": str(1 if seeds is None else seeds), "seed": str(seed or 0)})
        if updates is not None:
            overrides["ppo.updates"] = str(updates)
        if score is not None:
            overrides[configuration.score_key(method)] = score
        if time_budget is not None:
            runs.parse_duration(time_budget)
            overrides["run.time_budget"] = time_budget
        if step_budget is not None:
            overrides["run.step_budget"] = str(step_budget)
        config = configuration.resolve(env, method, preset or "paper", config_file, overrides)
        if log:
            config["trackers"] = trackers.settings(log, log_project, log_group)
        elif log_project is not None or log_group is not None:
            raise SflError("--log-project and --log-group name where --log wandb goes; add --log wandb")
        run_dir = out or Path("runs") / f"{env}-{method}-{time.strftime('%Y%m%d-%H%M%S')}"
    if dry_run:
        cost = plan.cost_per_update(config)
        shown = runs.without_environment(config)
        device_memory = memory.estimate(shown)
        if as_json:
            print_json({"run": str(run_dir), "config": shown, "cost_per_update": cost, "device_memory": device_memory,
                        "warnings": warnings})
        else:
            print_dry_run(str(run_dir), shown, cost, device_memory)
        return
    say = lambda text: stderr.print(text, highlight=False, markup=False, soft_wrap=True)
    with runs.writing(run_dir, say) if distributed.is_writer() else contextlib.nullcontext():
        if resume is not None:  # again, under the lock: from the updates done now
            config = plan.resume_config(resume, updates, time_budget, step_budget)
        if resume is not None and distributed.is_writer():
            runs.write_json(run_dir / runs.CONFIG, config)
        elif resume is None and distributed.is_writer():
            runs.create(run_dir, config)
        config = runs.without_environment(config)
        status = _train(config, run_dir, resume is not None, say)
    code = stopping.exit_code(status)
    if distributed.is_writer():
        if as_json:
            print_json({"run": str(run_dir), **status, "warnings": warnings})
        else:
            print_run(runs.summarize(run_dir))
    if code:
        raise typer.Exit(code)


def _train(config: dict, run_dir: Path, resume: bool, say) -> dict:
    """host_loop.run with a progress bar on stderr."""
    from sfl_cli import host_loop

    backends = config.get("trackers", {}).get("backends")
    logging = f", logging to {' and '.join(backends)}" if backends else ""
    stderr.print(f"training {config['env']['name']} with {config['method']} ({config['preset']} preset, "
                 f"{config['seeds']} seed(s)) into {run_dir}{logging}; compiling ...", highlight=False)
    with progress_bar(TextColumn("update {task.completed}/{task.total}"), BarColumn(),
                      TextColumn("{task.fields[info]}")) as progress:
        task = progress.add_task("train", total=config["ppo"]["updates"], info="")

        def on_update(done, total, row):
            test = f" · test success {row['test_success']:.2f}" if "test_success" in row else ""
            info = (f"{row['total_env_steps']:,} env steps · {row['steps_per_second']:,.0f} train steps/s · "
                    f"return {row['mean_return']:.2f} · success {row['success_rate']:.2f}{test}")
            progress.update(task, completed=done, info=info)

        return host_loop.run(config, run_dir, resume=resume, on_update=on_update, log=say)


MEMORY_ROWS = {"parameters": "parameters", "optimizer_state": "optimizer state (Adam)",
               "level_buffers": "level buffers (PLR, SFL)", "training_state": "= training state",
               "rollout_states": "update: rollout start and end states", "rollout_buffer": "update: rollout buffer",
               "ppo_step": "update: PPO step (shuffled batch, minibatch activations, gradients)",
               "update": "= update", "score_collection": "score collection (SFL)",
               "evaluation": "evaluation (test set, probe)", "total": "total: 2 × training state + largest phase"}


def print_dry_run(run_dir: str, config: dict, cost: dict, device_memory: dict) -> None:
    import json

    from rich.table import Table

    from sfl_cli.cli.common import stdout

    stdout.print(f"dry run: nothing written to {run_dir}, nothing compiled. Resolved config:", highlight=False)
    stdout.print(json.dumps(config, indent=2), highlight=False, markup=False)
    table = Table(title="env steps per update (the compute ledger; eval counts every episode at its step limit)",
                  header_style="bold")
    table.add_column("counter")
    table.add_column("per update", justify="right")
    table.add_column(f"over {config['ppo']['updates']:,} updates", justify="right")
    for key, value in cost.items():
        table.add_row(key, f"{value:,.0f}", f"{value * config['ppo']['updates']:,.0f}")
    stdout.print(table)
    table = Table(title=f"device memory, estimated from shapes ({config['seeds']} seed(s) on one device; the "
                        f"training state is held twice while a phase runs)", header_style="bold")
    table.add_column("part")
    table.add_column("MiB", justify="right")
    for key, label in MEMORY_ROWS.items():
        table.add_row(label, f"{device_memory[key] / 2**20:,.1f}")
    stdout.print(table)


@app.command()
def export(
    run_dir: Path = typer.Argument(..., help="Run directory written by `sfl train` (finished or stopped)."),
    to: List[str] = typer.Option(..., "--to", metavar="TRACKER", help="Tracker to replay metrics.parquet into, " +
                                 TRACKERS_HELP),
    log_project: Optional[str] = typer.Option(None, "--log-project", help=PROJECT_HELP),
    log_group: Optional[str] = typer.Option(None, "--log-group", help=GROUP_HELP),
    out: Optional[Path] = typer.Option(None, "--out", help="Where the tracker files go: OUT/tensorboard/seed-S and "
                                       "OUT/wandb (default the run directory; a TensorBoard directory that already "
                                       "holds event files is refused)."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary (run, to, seeds, rows, test_levels, root) "
                                 "as JSON on stdout."),
):
    """Replay a run's metrics (every row, x = total_env_steps, and the test-set success per level) into W&B or
    TensorBoard."""
    from sfl_cli import trackers

    summary = trackers.export(run_dir, trackers.settings(to, log_project, log_group), out)
    if as_json:
        print_json(summary)
    else:
        from sfl_cli.cli.common import stdout

        stdout.print(f"exported {summary['rows']} rows of seeds {', '.join(map(str, summary['seeds']))} from "
                     f"{summary['run']} to {' and '.join(summary['to'])} under {summary['root']}", highlight=False)
