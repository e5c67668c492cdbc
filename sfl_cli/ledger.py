"""The compute ledger of a run (docs/train.md, "The compute ledger"): cumulative env steps of training, scoring
and evaluation rollouts, and training wall time without compilation, over every session of the run.
`host_loop.run` keeps one, writes its counters into every metrics row and status.json, saves it with each
checkpoint and stops on its budgets."""

from __future__ import annotations

import time

import jax
import numpy as np


class CompileClock:
    """Seconds JAX spends tracing, lowering and compiling, from its monitoring events (the union of their
    time spans, so nested traces count once): training wall time is measured without them."""

    EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
              "/jax/core/compile/backend_compile_duration")
    spans: list = []
    _listening = False

    @classmethod
    def start(cls):
        if not cls._listening:
            jax.monitoring.register_event_time_span_listener(cls._record)
            cls._listening = True

    @classmethod
    def _record(cls, event, start, end, **_):
        if event in cls.EVENTS:
            cls.spans.append((start, end))

    @classmethod
    def seconds_between(cls, begin: float, end: float) -> float:
        total, reach = 0.0, begin
        for span_start, span_end in sorted(cls.spans):
            span_start, span_end = max(span_start, reach), min(span_end, end)
            if span_end > span_start:
                total, reach = total + span_end - span_start, span_end
        return total


class Ledger:
    """The counters of one run's seeds. Training and scoring steps are the same for every seed; evaluation
    steps are each seed's own (an evaluation runs until that seed's episodes have ended)."""

    def __init__(self, seeds: int, train: int = 0, scoring: int = 0, evaluation=None, wall: float = 0.0,
                 compile_seconds: float = 0.0):
        self.train_env_steps, self.scoring_env_steps = int(train), int(scoring)
        # a copy: a checkpoint's arrays are read-only, and evaluations add to these in place
        self.eval_env_steps = np.zeros(seeds, np.int64) if evaluation is None else np.array(evaluation, np.int64)
        self.wall_seconds, self.compile_seconds = float(wall), float(compile_seconds)
        self._prior = (self.wall_seconds, self.compile_seconds)
        CompileClock.start()
        self._session_start = time.time()

    @classmethod
    def restore(cls, saved, seeds: int, update: int, train_steps_per_update: int, refresh_every, scoring_per_refresh):
        """The ledger at a checkpoint of `update` updates: as saved with it, else (a checkpoint written before
        the ledger) its training and scoring steps, which follow from the update count, and no evaluation or
        time counted."""
        if saved is not None:
            return cls(seeds, saved["train_env_steps"], saved["scoring_env_steps"],
                       np.asarray(saved["eval_env_steps"]).reshape(seeds), saved["wall_seconds"], saved["compile_seconds"])
        refreshes = -(-update // refresh_every) if refresh_every else 0  # at updates 0, T, 2T, ...
        return cls(seeds, update * train_steps_per_update, refreshes * scoring_per_refresh)

    def tick(self) -> None:
        """Bring the times up to now: this session's wall time less its compilation, added to the earlier
        sessions'."""
        now = time.time()
        compiling = CompileClock.seconds_between(self._session_start, now)
        self.compile_seconds = self._prior[1] + compiling
        self.wall_seconds = self._prior[0] + (now - self._session_start) - compiling

    def counters(self, index: int) -> dict:
        """Seed `index`'s counters, as every metrics row carries them."""
        evaluation = int(self.eval_env_steps[index])
        return {"train_env_steps": self.train_env_steps, "scoring_env_steps": self.scoring_env_steps,
                "eval_env_steps": evaluation,
                "total_env_steps": self.train_env_steps + self.scoring_env_steps + evaluation,
                "wall_seconds": self.wall_seconds, "compile_seconds": self.compile_seconds}

    def largest(self) -> dict:
        """The counters of the seed that spent most (status.json's, and what a step budget counts)."""
        return self.counters(int(np.argmax(self.eval_env_steps)))

    def saved(self) -> dict:
        """What a checkpoint keeps."""
        return {"train_env_steps": np.asarray(self.train_env_steps), "scoring_env_steps": np.asarray(self.scoring_env_steps),
                "eval_env_steps": self.eval_env_steps, "wall_seconds": np.asarray(self.wall_seconds),
                "compile_seconds": np.asarray(self.compile_seconds)}
