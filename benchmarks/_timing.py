"""Shared timing helpers for the benchmark scripts."""

from __future__ import annotations

import statistics
import time

import lightning as L


class StepTimer(L.Callback):
    """Per-step compute time and the data-wait gap between steps, after a few warm-up steps."""

    def __init__(self, warmup: int = 2):
        self.warmup = warmup
        self.compute = 0.0
        self.wait = 0.0
        self.clouds = 0
        self.steps = 0
        self._end = None
        self._start = None

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        self._start = time.perf_counter()
        if self._end is not None and batch_idx >= self.warmup:
            self.wait += self._start - self._end

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self._end = time.perf_counter()
        if batch_idx >= self.warmup:
            self.compute += self._end - self._start
            parts = batch.values() if "cur" in batch else [batch]
            self.clouds += sum(len(b["clouds"]) for b in parts)
            self.steps += 1

    @property
    def step_time(self) -> float:
        return self.compute / max(self.steps, 1)


def fit_timed(module, datamodule, steps: int = 12, warmup: int = 2) -> StepTimer:
    timer = StepTimer(warmup)
    trainer = L.Trainer(
        max_epochs=1,
        limit_train_batches=steps,
        accelerator="auto",
        devices=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[timer],
    )
    trainer.fit(module, datamodule=datamodule)
    return timer


def median_time(fn, repeats: int, warmup: bool = True) -> float:
    """Median wall time of ``fn()`` over ``repeats`` calls, after one untimed call (allocator, caches)."""
    if warmup:
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)
