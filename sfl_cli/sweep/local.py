"""The local executor: each run a chain of `sfl train` child processes (`RunJob`, also what SLURM runs), a
pool of them at once."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

from sfl_cli import config as configuration, runs, stopping
from sfl_cli.errors import SflError
from sfl_cli.sweep.experiment import log_path, next_step, run_dir
from sfl_cli.sweep.spec import Run, Sweep, command_line


def environment(sweep: Sweep) -> dict:
    """The runs' environment: JAX's persistent compilation cache in EXP/jax-cache (or the spec's) unless
    JAX_COMPILATION_CACHE_DIR is set, caching every program, so that every run after the first of a kind,
    and every resume, loads its programs instead of compiling them."""
    env = dict(os.environ)
    if sweep.compilation_cache and "JAX_COMPILATION_CACHE_DIR" not in env:
        env["JAX_COMPILATION_CACHE_DIR"] = str((sweep.out / sweep.compilation_cache).absolute())
    env.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    return env


class Interrupted(SflError):
    """The local sweep was stopped by a signal: every `sfl train` it ran checkpointed and exited, no new one
    started. Its exit code is the shell's, 128 + the signal's number (143 for SIGTERM, 130 for SIGINT)."""

    def __init__(self, name: str, stopped: list[str]):
        self.exit_code = 128 + getattr(signal, name).value
        runs_text = f" ({', '.join(stopped)} checkpointed)" if stopped else ""
        super().__init__(f"sweep interrupted by {name}{runs_text}; run the sweep again to resume")


class RunJob:
    """One run, to its end: every `sfl train` it needs in turn (start or resume, then the next budget with
    `snapshots`), each a child process logging to EXP/logs/NAME.log. The callable of both executors; on
    SLURM, submitit calls `checkpoint` at preemption and at the time limit: the child is sent SIGTERM (it
    checkpoints at its next update boundary) and the same job is requeued, to resume."""

    program: list[str] | None = None  # the `sfl` to run (default this Python's `-m sfl_cli`; tests swap it)
    poll_seconds = 5.0  # how often a run that waits for the copy of the run it matches (match_steps) looks again

    def __init__(self, run: Run, out: Path, env: dict | None = None):
        self.run, self.out, self.env = run, Path(out).absolute(), env
        # run name -> whether its job has ended (the local executor's; None: wait as long as the job may)
        self.ended: Callable[[str], bool] | None = None
        self.program = self.program  # the class's, as the instance's: it travels to a SLURM node with the job
        self._child = None
        # The local executor's: each `sfl train` in a session of its own, so that a signal reaches it once, from
        # `interrupt` (a terminal's Ctrl-C or a signal to the sweep's process group would reach it too).
        self.own_session = False
        self._stop_signal: str | None = None  # the signal `interrupt` was given: start no `sfl train` after it
        self._signalled = False  # whether the running child was sent a signal by `interrupt`
        self._lock = threading.RLock()  # re-entered by a second signal's handler

    def __getstate__(self):  # what submitit sends to the node: the run, not the child process
        return {"run": self.run, "out": self.out, "env": self.env, "program": self.program, "_child": None,
                "ended": None, "own_session": False, "_stop_signal": None, "_signalled": False}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._lock = threading.RLock()

    def __call__(self) -> dict:
        log = log_path(self.out, self.run)
        log.parent.mkdir(parents=True, exist_ok=True)
        while self._stop_signal is None and (step := next_step(self.run, self.out)) is not None:
            args, why = step
            if args is None:  # the run it matches (being trained beside it) has not made that copy yet
                if self.ended is not None and self.ended(self.run.match_steps):
                    again = next_step(self.run, self.out, act=False)
                    if again is not None and again[0] is None:
                        raise SflError(f"run {self.run.name}: {self.run.match_steps} ended, and it {why}")
                    continue
                time.sleep(self.poll_seconds)
                continue
            with open(log, "a") as handle:
                handle.write(f"# {why}: {command_line(args)}\n")
                handle.flush()
                program = self.program or [sys.executable, "-m", "sfl_cli"]
                # SLURM signals every process of the job at its time limit (submitit's USR2): only this
                # process acts on it (`checkpoint`), so the child ignores it (and is sent SIGTERM instead).
                # (A job on SLURM runs in one thread; the local executor's threads start no preexec_fn.)
                on_slurm = "SLURM_JOB_ID" in os.environ
                # If this process ends (stopped, killed), the trainer stops at its next update boundary with a
                # checkpoint rather than train on unwatched (stopping.PARENT_ENV).
                env = {**(os.environ if self.env is None else self.env), stopping.PARENT_ENV: str(os.getpid())}
                with self._lock:
                    if self._stop_signal is not None:
                        break
                    self._child = subprocess.Popen([*program, *args], stdout=handle, stderr=subprocess.STDOUT,
                                                   env=env, preexec_fn=_ignore_usr2 if on_slurm else None,
                                                   start_new_session=self.own_session)
                    self._signalled = False
                code = self._child.wait()
                with self._lock:
                    self._child = None
            if self._stop_signal is not None:
                break
            if code != 0:
                tail = log.read_text().strip().splitlines()[-1:] or [""]
                raise SflError(f"run {self.run.name}: `{command_line(args)}` exited with {code} ({tail[0][:200]}); "
                               f"log in {log}")
        if self._stop_signal is not None:
            return {}
        return runs.read_json(run_dir(self.out, self.run) / runs.STATUS)

    def interrupt(self, name: str) -> None:
        """The local sweep's signal `name` (SIGTERM, SIGINT): passed on to the running `sfl train` (the first
        makes it checkpoint at its next update boundary, a second ends it at once, as for `sfl train` itself),
        and no `sfl train` starts after it."""
        with self._lock:
            self._stop_signal = self._stop_signal or name
            if self._child is not None and self._child.poll() is None:
                self._child.send_signal(getattr(signal, name))
                self._signalled = True

    def stop(self, timeout: float = 60.0) -> None:
        """`interrupt("SIGTERM")`, and wait for the running `sfl train` to checkpoint and exit (killed after
        `timeout` s). Called from submitit's signal handler while `__call__` waits on the child (holding
        Popen's wait lock), so this waits with waitpid itself."""
        self.interrupt("SIGTERM")
        child = self._child
        if child is None or not self._signalled:
            return
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                if os.waitpid(child.pid, os.WNOHANG)[0]:
                    return
            except ChildProcessError:
                return
            time.sleep(0.1)
        child.kill()

    def checkpoint(self, *args, **kwargs):
        import submitit

        self.stop()
        job = RunJob(self.run, self.out, self.env)
        job.program = self.program
        return submitit.helpers.DelayedSubmission(job)


def _ignore_usr2() -> None:
    signal.signal(signal.SIGUSR2, signal.SIG_IGN)


def default_concurrency(todo: list[Run]) -> int:
    """Runs at once on this machine: one per core, at most as many as fit in the available memory
    (each run's estimated memory, `sfl_cli.memory`, plus 1 GiB for the process and its compiler)."""
    from sfl_cli import memory

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    try:
        available = next(int(line.split()[1]) * 1024 for line in open("/proc/meminfo")
                         if line.startswith("MemAvailable:"))
    except (OSError, StopIteration):
        available = None
    need = 2**30
    for run in todo:
        overrides = {**dict(run.sets), "seeds": str(run.seeds), "seed": str(run.seed)}
        config = configuration.resolve(run.env, run.method, run.preset, None, overrides)
        need = max(need, 2**30 + memory.estimate(config)["total"])
    fit = cores if available is None else max(1, available // need)
    return max(1, min(cores, fit, len(todo) or 1))


def run_local(sweep: Sweep, todo: list[Run], concurrent: int, on_event: Callable[[str, Run, Any], None]) -> dict:
    """Runs `todo`, `concurrent` at a time, each as its RunJob; -> {name: status or the error's text}."""
    from concurrent.futures import ThreadPoolExecutor, as_completed

    env = environment(sweep)
    results = {}
    ended = set()  # the runs whose job has ended: a run that waits for one of them (match_steps) waits no more
    jobs = []
    for run in todo:
        job = RunJob(run, sweep.out, env)
        job.ended = lambda name: name in ended or name not in names
        job.own_session = True
        jobs.append(job)
    names, stop = {run.name for run in todo}, []

    def on_signal(number, frame):  # SIGTERM or SIGINT, in the main thread: every running trainer is told
        stop.append(signal.Signals(number).name)
        for job in jobs:
            job.interrupt(stop[-1])

    previous = {}
    if threading.current_thread() is threading.main_thread():
        previous = {number: signal.signal(number, on_signal) for number in (signal.SIGTERM, signal.SIGINT)}
    try:
        with ThreadPoolExecutor(max_workers=concurrent) as pool:
            futures = {pool.submit(_local_job, job, on_event): job.run for job in jobs}
            for future in as_completed(futures):
                run = futures[future]
                ended.add(run.name)
                try:
                    results[run.name] = future.result()
                    if not stop:
                        on_event("done", run, results[run.name])
                except SflError as error:
                    results[run.name] = str(error)
                    if not stop:
                        on_event("failed", run, str(error))
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)
    if stop:
        raise Interrupted(stop[0], [job.run.name for job in jobs if job._signalled])
    return results


def _local_job(job: RunJob, on_event) -> dict:
    if job._stop_signal is None:
        on_event("start", job.run, None)
    return job()
