"""Sweeps: a declarative grid of `sfl train` runs (a TOML spec) under one experiment directory, run by a local
pool of processes or by SLURM through submitit (docs/sweeps.md).

    EXP/sweep.json     the resolved runs (what each one is); a later spec may add runs, not change these
    EXP/runs/NAME/     each run's directory (the one run-directory format, `sfl_cli.runs`)
    EXP/logs/NAME.log  the stdout and stderr of every `sfl train` of the run
    EXP/steps/NAME/, EXP/time/NAME/  with `snapshots = true`: a copy of the run at each budget it reached
    EXP/steps-0.25/NAME/, ...        with `snapshots = [0.25, 0.5, 1]`: copies at those fractions of each budget
    EXP/earlier/KIND-AMOUNT/NAME/    a snapshot that sits at no fraction of the run's grown budget
    EXP/slurm/         submitit's job files (slurm executor)

Every run is a plain `sfl train` process: a new run is started with `--out`, an unfinished one (killed,
preempted, interrupted) continued with `--resume`, a finished one (or one stopped by its budget) skipped. A run's budgets may grow in a later spec: it continues
where it stopped, and its snapshots move to the fractions of the new budgets they sit at.

`spec` reads the spec, `experiment` keeps the experiment directory, `local` and `slurm` are the executors;
this package holds their public names.
"""

from sfl_cli.sweep.experiment import (EARLIER, SNAPSHOT_FILE, STOPPED_BY, Growth, growth, lock, log_path, next_step, plan, record, run_dir,
                                      snapshot, snapshot_labels, snapshot_path, status, stopped_by, stored_runs,
                                      take_owed_snapshots)
from sfl_cli.sweep.local import Interrupted, RunJob, default_concurrency, environment, run_local
from sfl_cli.sweep.slurm import queued, slurm_executor, submit_slurm, wait_slurm
from sfl_cli.sweep.spec import (BUDGET_KINDS, EXECUTORS, SLURM_KEYS, SWEEP_FILE, SWEEP_KEYS, Run, Sweep, command_line,
                                load, select, snapshot_label, spec_line)

__all__ = ["BUDGET_KINDS", "EARLIER", "Growth", "growth", "EXECUTORS", "Interrupted", "SLURM_KEYS", "SNAPSHOT_FILE", "STOPPED_BY", "SWEEP_FILE", "SWEEP_KEYS", "Run", "RunJob",
           "Sweep", "command_line", "default_concurrency", "environment", "load", "lock", "log_path", "next_step",
           "plan", "queued", "record", "run_dir", "run_local", "select", "slurm_executor", "snapshot", "snapshot_label", "snapshot_labels", "snapshot_path",
           "spec_line", "status", "stopped_by", "stored_runs", "submit_slurm", "wait_slurm"]
