"""sfl train."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer
from rich.progress import BarColumn, TextColumn

from sfl_cli.cli.common import app, parse_sets, print_json, print_run, progress_bar, stderr
from sfl_cli.errors import SflError


@app.command()
def train(
    env: Optional[str] = typer.Option(None, "--env", help="minigrid, jaxnav, jaxnav-multi or xland (meta-RL on "
                                      "XLand-Minigrid rulesets: dr, plr or sfl)."),
    method: str = typer.Option("sfl", "--method", help="Curriculum: sfl, dr (domain randomisation), plr, robust-plr, "
                               "accel, robust-accel, or perfect-regret (the oracle: SFL with score 1-p on solvable "
                               "levels only)."),
    score: Optional[str] = typer.Option(None, "--score", help="Level score. plr, robust-plr, accel, robust-accel: "
                                        "maxmc (default), pvl, l1, learnability, peak:P (0<P<1), uniform, linear0, "
                                        "linear1. sfl: learnability (default), peak:P, uniform, linear0, linear1, "
                                        "perfect_regret (1-p; the perfect-regret default)."),
    preset: str = typer.Option("paper", "--preset", help="paper (published settings), paper-table (the paper's "
                               "table where it differs), or cpu (small, learns on a laptop CPU; not the paper's)."),
    seeds: int = typer.Option(1, "--seeds", help="Seeds trained together in one compiled program."),
    seed: int = typer.Option(0, "--seed", help="First seed; seed i of the run is SEED + i."),
    config_file: Optional[Path] = typer.Option(None, "--config", help="TOML file of overrides ([ppo] lr = 1e-4)."),
    sets: List[str] = typer.Option([], "--set", help="Override a config key, dotted: --set ppo.lr=1e-4, "
                                   "--set sfl.buffer_size=500, --set env.params.n_walls=30 (repeatable)."),
    updates: Optional[int] = typer.Option(None, "--updates", help="Number of PPO updates (overrides the preset); "
                                          "for xland, of meta-updates (each one PPO step per ppo.chunk_steps)."),
    time_budget: Optional[str] = typer.Option(None, "--time-budget", help="Stop cleanly after this wall time "
                                              "(e.g. 30m, 2h), for compute-matched comparisons; resumable."),
    out: Optional[Path] = typer.Option(None, "--out", help="Run directory (default runs/ENV-METHOD-TIMESTAMP)."),
    resume: Optional[Path] = typer.Option(None, "--resume", help="Continue the run in this directory after a kill."),
    as_json: bool = typer.Option(False, "--json", help="Print the final status as JSON on stdout."),
    multi_host: bool = typer.Option(False, "--distributed", help="Join a multi-host run (jax.distributed): run the "
                                    "same command on every host, with --out on a shared filesystem. The coordinator "
                                    "is found on SLURM, Open MPI, Kubernetes and Cloud TPU; elsewhere set "
                                    "JAX_COORDINATOR_ADDRESS=HOST:PORT, SFL_NUM_PROCESSES and SFL_PROCESS_ID."),
):
    """Train PPO on a curriculum; writes a run directory that every evaluation command reads."""
    import time

    from sfl_cli import config as configuration
    from sfl_cli import distributed, runs
    from sfl_cli import train as training

    if multi_host:
        if out is None and resume is None:
            raise SflError("--distributed needs --out DIR (or --resume DIR) on a filesystem every host shares")
        distributed.initialize()
    if resume is not None:
        config = runs.read_config(resume)
        config.pop("versions", None)
        if time_budget is not None:
            config["run"]["time_budget"] = time_budget
        run_dir = resume
    else:
        if env is None:
            raise SflError("give --env (minigrid, jaxnav, jaxnav-multi or xland), or --resume RUN_DIR")
        overrides = parse_sets(sets)
        overrides.update({"seeds": str(seeds), "seed": str(seed)})
        if updates is not None:
            overrides["ppo.updates"] = str(updates)
        if score is not None:
            overrides[configuration.score_key(method)] = score
        if time_budget is not None:
            training.parse_duration(time_budget)
            overrides["run.time_budget"] = time_budget
        config = configuration.resolve(env, method, preset, config_file, overrides)
        run_dir = out or Path("runs") / f"{env}-{method}-{time.strftime('%Y%m%d-%H%M%S')}"
        if distributed.is_writer():
            runs.create(run_dir, config)
    stderr.print(f"training {config['env']['name']} with {config['method']} ({config['preset']} preset, "
                 f"{config['seeds']} seed(s)) into {run_dir}; compiling ...", highlight=False)
    with progress_bar(TextColumn("update {task.completed}/{task.total}"), BarColumn(),
                      TextColumn("{task.fields[info]}")) as progress:
        task = progress.add_task("train", total=config["ppo"]["updates"], info="")

        def on_update(done, total, row):
            test = f" · test success {row['test_success']:.2f}" if "test_success" in row else ""
            info = (f"{row['env_steps']:,} steps · {row['steps_per_second']:,.0f} steps/s · "
                    f"return {row['mean_return']:.2f} · success {row['success_rate']:.2f}{test}")
            progress.update(task, completed=done, info=info)

        status = training.run(config, run_dir, resume=resume is not None, on_update=on_update,
                              log=lambda text: stderr.print(text, highlight=False))
    if not distributed.is_writer():
        return
    if as_json:
        print_json({"run": str(run_dir), **status})
    else:
        print_run(runs.summarize(run_dir))
