"""sfl sweep: a grid of training runs from a TOML spec, run locally or on SLURM (docs/sweeps.md)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import typer

from sfl_cli.cli.common import app, print_json, stderr, stdout
from sfl_cli.errors import SflError


@app.command()
def sweep(
    spec: str = typer.Argument(..., metavar="SWEEP.toml | status",
                               help="The sweep spec (TOML: [sweep], [grid], [slurm]; docs/sweeps.md), or `status` "
                                    "followed by an experiment directory."),
    directory: Optional[Path] = typer.Argument(None, metavar="[DIR]", help="With `status`: the experiment directory."),
    out: Optional[Path] = typer.Option(None, "--out", help="Experiment directory (default the spec's [sweep] out): "
                                       "runs/NAME, logs/NAME.log and sweep.json, the runs it was started with."),
    executor: Optional[str] = typer.Option(None, "--executor", help="local (processes on this machine) or slurm "
                                           "(one job array through submitit, needs sbatch; requeued on preemption "
                                           "and time limit); default the spec's [sweep] executor, else local."),
    concurrent: Optional[int] = typer.Option(None, "--concurrent", "-j", min=1, help="local: runs at once (default "
                                             "the spec's, else one per core, at most as many as fit in memory)."),
    dry_run: bool = typer.Option(False, "--dry-run", help="List every run and the `sfl train` command it needs next "
                                 "(start, resume, or none: done); start and write nothing."),
    only: list[str] = typer.Option([], "--only", metavar="KEY=VALUE", help="Run only the runs matching KEY=VALUE "
                                   "(env, method, score or name; VALUE may be a shell pattern, e.g. name='minigrid-60walls-*'; "
                                   "repeatable: all must match); the rest wait."),
    wait: bool = typer.Option(False, "--wait", help="slurm: wait until every job has ended, then print the status "
                              "(default: print the job ids and return; watch with `sfl sweep status DIR`)."),
    as_json: bool = typer.Option(False, "--json", help="Print the status rows (with --dry-run: the runs, their "
                                 "budgets and commands; slurm without --wait: the job ids) as JSON on stdout."),
):
    """Run a sweep: the grid of a spec (envs × methods × seeds or seed groups × --set variants × budgets, less
    its exclusions) as named runs under one experiment directory. Idempotent: finished runs (and runs stopped by
    their budget) are skipped, unfinished ones resumed with `sfl train --resume`, new ones started; a spec that
    changes a run the directory holds is refused, except that its budgets may grow (it continues where it
    stopped; its snapshots move to the new fractions they sit at). `sfl sweep status DIR`: a table of the runs (state, updates,
    total_env_steps, wall time, the limit that stopped each)."""
    from sfl_cli import sweep as sweeps

    if spec == "status":
        if directory is None:
            raise SflError("give the experiment directory: sfl sweep status DIR")
        show_status(sweeps.status(directory), as_json)
        return
    if directory is not None:
        raise SflError(f"unexpected argument {directory}; `sfl sweep SWEEP.toml` takes one spec (or: sfl sweep status DIR)")
    plan = sweeps.load(spec, out, executor, concurrent)
    chosen = sweeps.select(plan, only) if only else None
    growths = sweeps.record(plan, write=False, chosen=chosen)
    steps = sweeps.plan(plan, chosen, growths)
    for grown in growths.values():
        stderr.print(("dry run: " if dry_run else "") + grown.describe(), highlight=False, markup=False, soft_wrap=True)
    todo = [run for run, step in steps if step is not None]
    if dry_run:
        rows = [{"name": run.name, "step_budget": run.step_budget, "time_budget": run.time_budget,
                 "match_steps": run.match_steps, "next": None if step is None else step[1],
                 "command": None if step is None or step[0] is None else sweeps.command_line(step[0])}
                for run, step in steps]
        if as_json:
            print_json({"out": str(plan.out), "executor": plan.executor, "runs": rows})
        else:
            stdout.print(f"dry run: {len(rows)} runs in {plan.out} ({len(todo)} to run, executor {plan.executor}); "
                         "nothing started or written", highlight=False)
            for row in rows:
                stdout.print(f"{row['name']}: " + (row["command"] or row["next"] or "done"), highlight=False,
                             markup=False)
        return
    training = {run.name for run in todo}
    for run, step in steps:  # a run that waits for a copy no run of this call will make would wait forever
        if step is not None and step[0] is None and run.match_steps not in training:
            raise SflError(f"run {run.name} stops where {run.match_steps} stopped, and it {step[1]}: "
                           f"train {run.match_steps} first, or with it (--only name={run.match_steps})")
    if plan.executor == "slurm":
        sweeps.slurm_executor(plan)  # refuses before anything is written when SLURM is out of reach
    with sweeps.lock(plan.out):
        sweeps.record(plan, chosen=chosen)
        sweeps.take_owed_snapshots(plan.out, [run for run, step in steps if step is None])
        say = lambda text: stderr.print(f"[{time.strftime('%H:%M:%S')}] {text}", highlight=False, markup=False)
        done = len(steps) - len(todo)
        if plan.executor == "slurm":
            submitted = sweeps.submit_slurm(plan, todo) if todo else []
            waiting = len(todo) - len(submitted)
            if submitted:
                say(f"{len(submitted)} runs submitted as SLURM job array {submitted[0]['job_id'].split('_')[0]} "
                    f"({done} done before, {waiting} queued before); watch with: sfl sweep status {plan.out}")
            else:
                say(f"nothing to submit: {done} runs done, {waiting} with a job in the queue")
            if not wait:
                if as_json:
                    print_json({"out": str(plan.out), "jobs": submitted})
                else:
                    for job in submitted:
                        stdout.print(f"{job['name']}: job {job['job_id']}", highlight=False)
                return
            sweeps.wait_slurm(plan.out)
            failed = {}
        else:
            jobs = concurrent or plan.concurrent or sweeps.default_concurrency(todo)
            say(f"{len(todo)} runs to train in {plan.out}, {jobs} at a time ({done} done before); logs in "
                f"{plan.out / 'logs'}")

            def on_event(kind, run, detail):
                if kind == "start":
                    say(f"{run.name}: training (log {sweeps.log_path(plan.out, run)})")
                elif kind == "done":
                    say(f"{run.name}: {detail.get('state')} after {detail.get('updates_done')} updates, "
                        f"{detail.get('total_env_steps', 0):,} env steps")
                else:
                    say(f"{run.name}: failed: {detail}")

            try:
                results = sweeps.run_local(plan, todo, jobs, on_event)
            except sweeps.Interrupted:
                show_status(sweeps.status(plan.out), as_json)
                raise
            failed = {name: result for name, result in results.items() if isinstance(result, str)}
    show_status(sweeps.status(plan.out), as_json)
    if failed:
        name = next(iter(failed))
        raise SflError(f"{len(failed)} of {len(todo)} runs failed ({name}: see {sweeps.log_path(plan.out, name)}); "
                       f"run the sweep again to resume them")


def show_status(rows: list[dict], as_json: bool) -> None:
    if as_json:
        print_json(rows)
        return
    from rich.table import Table

    table = Table(header_style="bold")
    columns = ["run", "state", "updates", "total_env_steps", "wall", "stopped by"]
    columns += ["snapshots"] * any(row["snapshots"] for row in rows) + ["job"] * any(row["job_id"] for row in rows)
    for column in columns:
        table.add_column(column, justify="right" if column in ("updates", "total_env_steps", "wall") else "left",
                         no_wrap=column == "run")
    for row in rows:
        updates = "—" if row["updates_done"] is None else f"{row['updates_done']}/{row['updates_total']}"
        steps = "—" if row["total_env_steps"] is None else f"{row['total_env_steps']:,}"
        wall = "—" if row["wall_seconds"] is None else f"{row['wall_seconds']:.0f} s"
        cells = {"run": row["name"], "state": row["state"], "updates": updates, "total_env_steps": steps,
                 "wall": wall, "stopped by": row["stopped_by"] or "—", "snapshots": ", ".join(row["snapshots"]) or "—",
                 "job": row["job_id"] or "—"}
        table.add_row(*(cells[column] for column in columns))
    stdout.print(table)
