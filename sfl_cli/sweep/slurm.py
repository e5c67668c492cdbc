"""The SLURM executor: one job array through submitit, its queue and its wait."""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path

from sfl_cli import runs
from sfl_cli.errors import SflError
from sfl_cli.sweep.local import RunJob, environment
from sfl_cli.sweep.spec import SLURM_KEYS, Run, Sweep


def slurm_executor(sweep: Sweep):
    """submitit's SLURM executor with the spec's [slurm] settings; SflError when submitit is not installed or
    sbatch is not on PATH (a machine that cannot submit to SLURM)."""
    if shutil.which("sbatch") is None:
        raise SflError("the slurm executor needs sbatch on PATH (run the sweep on a SLURM login node), or use "
                       "--executor local")
    try:
        reached = subprocess.run(["sinfo", "-h", "-o", "%P"], capture_output=True, text=True, timeout=30)
        problem = None if reached.returncode == 0 else (reached.stderr.strip().splitlines() or ["no answer"])[-1]
    except (OSError, subprocess.TimeoutExpired) as error:
        problem = str(error)
    if problem is not None:
        raise SflError(f"SLURM is not reachable from here (sinfo: {problem}); check that slurmctld runs and "
                       "slurm.conf is found, or use --executor local")
    try:
        import submitit
    except ImportError:
        raise SflError("the slurm executor needs submitit: pip install \"sfl-cli[cluster]\"") from None
    executor = submitit.AutoExecutor(folder=str(sweep.out.absolute() / "slurm" / "%j"), cluster="slurm")
    parameters = {"name": f"sfl-{sweep.out.absolute().name}", "nodes": 1, "tasks_per_node": 1}
    for key, value in sweep.slurm.items():
        if key == "time":
            value = max(1, round(runs.parse_duration(str(value)) / 60))
        parameters[SLURM_KEYS[key]] = value
    executor.update_parameters(**parameters)
    return executor


def queued(out: Path) -> dict[str, str]:
    """{run name: job id} of the experiment's jobs still in SLURM's queue (pending, running or requeued)."""
    path = Path(out) / "jobs.json"
    jobs = {job["name"]: job["job_id"] for job in (runs.read_json(path) if path.exists() else [])}
    if not jobs:
        return {}
    listed = subprocess.run(["squeue", "-h", "-r", "-o", "%i", "-j", ",".join(sorted(set(jobs.values())))],
                            capture_output=True, text=True)
    waiting = set(listed.stdout.split()) if listed.returncode == 0 else set()
    return {name: job for name, job in jobs.items() if job in waiting}


def submit_slurm(sweep: Sweep, todo: list[Run]) -> list[dict]:
    """One SLURM job array of the runs of `todo` that have no job in the queue already, one task per run;
    -> [{name, job_id}] (also in EXP/jobs.json)."""
    executor = slurm_executor(sweep)
    waiting = queued(sweep.out)
    todo = [run for run in todo if run.name not in waiting]
    if not todo:
        return []
    env = environment(sweep)
    with executor.batch():
        jobs = [executor.submit(RunJob(run, sweep.out, env)) for run in todo]
    submitted = [{"name": run.name, "job_id": job.job_id} for run, job in zip(todo, jobs)]
    path = sweep.out / "jobs.json"
    earlier = runs.read_json(path) if path.exists() else []
    runs.write_json(path, earlier + submitted)
    return submitted


def wait_slurm(out: Path, poll: float = 5.0) -> None:
    """Until none of the experiment's jobs is in SLURM's queue any more (a requeued job stays in it)."""
    while queued(out):
        time.sleep(poll)
