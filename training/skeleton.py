"""The training skeleton of ``wmgen train``, ``wmgen train-vae`` and ``wmgen train-decoder``:
the run folder and its checks, exact resume, atomic checkpoints, metrics, the progress bar and
the summary. A command supplies only its ``TrainingStep``: the model, optimiser and schedule,
the loss of one step, and what a checkpoint holds besides the training state.

    RUN/train_config.json    the command's config (a --resume must match it, resume_free aside)
    RUN/metrics.jsonl        one JSON line per logged step: step, lr, grad_norm, elapsed_s, losses
    RUN/latest.json          {"checkpoint": "step_000400", "step": 400}   <- replaced atomically
    RUN/step_000400/         written as RUN/.step_000400.tmp, then renamed into place
        training_state.safetensors / training_state.json   (optimizer, scheduler, torch RNG, step)
        + the command's model files (``TrainingStep.checkpoint``)
    RUN/train_summary.json   what ``TrainingRun.train`` returns

Batches and noise of step k depend only on (seed, k) and the rank, and the torch RNG travels in
the checkpoint, so a run killed at any moment and resumed continues exactly as the
uninterrupted run would have. Under DDP (``wmgen.training.distributed``) every rank takes its
slice of the same draw and only rank 0 writes.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
from wmgen.training.checkpoint import (
    load_training_state,
    resume_checkpoint,
    write_step_folder,
    write_training_state,
)
from wmgen.training.distributed import DistributedContext

from wmgen.errors import WmgenError
from wmgen.fileio import atomic_write_json, atomic_write_text, check_output_dir

TRAINING_STATE = ("training_state.safetensors", "training_state.json")
"""The skeleton's files in every step folder: a step folder lacking one cannot be resumed from."""

RESUME_FREE = ("out", "steps", "resume", "progress")
"""Config fields a --resume may change, unless a command names its own."""


class TrainingError(WmgenError, RuntimeError):
    """Training cannot go on (non-finite loss, mismatched resume, ...)."""


def one_cycle(total: int, pct_start: float, start: float = 1 / 25, final: float = 1e-4):
    """The 1cycle schedule (Smith 2018) as a multiplier of the peak rate: linear warm-up from
    ``start`` over ``pct_start`` of the steps, then cosine annealing to ``final``.
    (torch's OneCycleLR divides by zero when the warm-up is exactly one step.)"""
    warm = max(1, round(pct_start * total))

    def factor(step: int) -> float:
        if step < warm:
            return start + (1.0 - start) * step / warm
        progress = min(1.0, (step - warm) / max(1, total - warm))
        return final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * progress))

    return factor


def step_seed(seed: int, step: int, salt: int = 0) -> int:
    """A generator seed that depends only on (seed, step, salt): exact resume."""
    return int(np.random.default_rng([seed, step, salt]).integers(2**62))


class StepSampler(torch.utils.data.Sampler):
    """Yields, for steps start..steps-1, this rank's slice of a (seed, step)-seeded draw."""

    def __init__(self, size: int, batch: int, steps: int, start: int, seed: int, rank: int, world: int) -> None:
        self.size, self.batch, self.steps, self.start = size, batch, steps, start
        self.seed, self.rank, self.world = seed, rank, world

    def indices(self, step: int) -> list[int]:
        rng = np.random.default_rng([self.seed, step])
        draw = rng.integers(0, self.size, size=self.batch * self.world)
        return draw[self.rank * self.batch : (self.rank + 1) * self.batch].tolist()

    def __iter__(self):
        for step in range(self.start, self.steps):
            yield self.indices(step)

    def __len__(self) -> int:
        return max(0, self.steps - self.start)


@dataclass
class Step:
    """One optimisation step, as a command's ``TrainingStep`` sees it."""

    index: int  # 0-based: its batch and noise depend only on (seed, index, rank)
    batch: dict  # the collated batch, on the run's device
    indices: list[int]  # the batch's dataset indices (this rank's slice)
    generator: torch.Generator  # seeded from (seed, index, rank): the step's noise

    @property
    def done(self) -> int:
        """Steps taken once this one is: the number of the step folder it may land in."""
        return self.index + 1


@dataclass
class Checkpoint:
    """What a command puts into a step folder beside the training state."""

    write: Callable[[Path], None]  # writes the model files into the (temporary) step folder
    state: dict = field(default_factory=dict)  # more fields of training_state.json
    tensors: dict[str, torch.Tensor] = field(default_factory=dict)  # more tensors of training_state.safetensors
    metrics: dict = field(default_factory=dict)  # more fields of this step's metrics line (logged even off log_every)


class TrainingStep:
    """A command's part of a run, built by the ``build(resume_from)`` given to ``TrainingRun.train``:
    the model (with the weights of step folder ``resume_from`` when resuming), ``optimizer``,
    ``scheduler``, and ``params``, the parameters whose gradient norm is clipped to ``grad_clip``.
    The skeleton restores the optimizer, scheduler and RNG itself."""

    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    params: list[torch.nn.Parameter]
    grad_clip: float = 1.0

    def loss(self, step: Step) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """(total, {name: term}) of one step; the skeleton checks it, backpropagates and steps."""
        raise NotImplementedError

    def after_update(self, step: Step) -> None:
        """Runs after the optimizer step (an EMA of the weights, ...)."""

    def checkpoint(self, step: Step) -> Checkpoint:
        """What step folder ``step.done`` holds besides the training state (rank 0 only)."""
        raise NotImplementedError

    def saved(self, step: Step, folder: Path) -> None:
        """Runs once ``folder``, the checkpoint of ``step``, is in place (rank 0 only)."""

    def close(self) -> None:
        """Runs when the run ends, finished or not."""


def to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}


class TrainingRun:
    """A run folder and the loop that fills it. Constructing one checks the folder
    (``wmgen.fileio.check_output_dir``: an existing run is refused without ``cfg.resume``) and,
    on --resume, the settings against the saved train_config.json, so a refusal comes before any
    data is read; ``train(dataset, build)`` does the rest.

    ``cfg``: the command's config dataclass, with at least out, steps, batch_size, seed,
    checkpoint_every, log_every, keep_checkpoints, resume and progress. ``required``: the
    command's files a step folder must hold to be resumed from; ``postfix``: the values the
    progress bar shows (None: all); ``batch_unit``: what a batch item is, for the summary's
    "<unit>_per_s" (None: no such field).
    """

    def __init__(
        self, cfg, *, desc: str, required: tuple[str, ...] = (), resume_free: tuple[str, ...] = RESUME_FREE,
        postfix: tuple[str, ...] | None = None, batch_unit: str | None = None,
        device: torch.device | None = None, loader_workers: int = 0, dist: DistributedContext | None = None,
    ) -> None:
        self.cfg, self.desc, self.required, self.postfix, self.batch_unit = cfg, desc, required, postfix, batch_unit
        self.device, self.loader_workers = device or torch.device("cpu"), loader_workers
        self.dist = dist or DistributedContext()
        self.folder = Path(cfg.out)
        self.config = json.loads(json.dumps(asdict(cfg), default=str))  # as train_config.json holds it
        if self.dist.is_main:
            check_output_dir(self.folder, resume=cfg.resume, kind="run")
            if cfg.resume and (self.folder / "latest.json").is_file():
                self._check_settings(resume_free)

    def _check_settings(self, resume_free: tuple[str, ...]) -> None:
        saved_path = self.folder / "train_config.json"
        if not saved_path.is_file():
            raise TrainingError(f"{self.folder}: --resume, but the run has no train_config.json to check the "
                                "arguments against; train into a new --out")
        saved = json.loads(saved_path.read_text())
        # a field added since the run was written reads as its default
        defaults = {f.name: f.default for f in fields(self.cfg) if f.default is not MISSING}
        diff = [k for k in self.config if k not in resume_free and saved.get(k, defaults.get(k)) != self.config[k]]
        if diff:
            raise TrainingError(
                f"{self.folder}: --resume with different settings "
                f"({', '.join(f'{k}: {saved.get(k)!r} -> {self.config[k]!r}' for k in diff)}); "
                "resume with the original arguments or train into a new --out"
            )

    def train(self, dataset, build: Callable[[Path | None], TrainingStep]) -> dict:
        """Run to ``cfg.steps``: ``build(resume_from)`` makes the command's step (``resume_from``:
        the newest sound step folder under --resume, else None), after which the folder is
        created; returns the summary, also written to RUN/train_summary.json by rank 0."""
        cfg, dist = self.cfg, self.dist
        resume_from = None
        if cfg.resume and self.folder.is_dir():
            resume_from = resume_checkpoint(self.folder, (*self.required, *TRAINING_STATE), warn=dist.is_main)
        torch.manual_seed(cfg.seed + dist.rank)
        job = build(resume_from)
        try:
            if dist.is_main:  # only now: a refusal while building leaves no trace
                self.folder.mkdir(parents=True, exist_ok=True)
                atomic_write_json(self.folder / "train_config.json", self.config)
            dist.barrier()
            start = 0
            if resume_from is not None:
                start = int(load_training_state(resume_from, job.optimizer, job.scheduler)["step"])
            if dist.is_main:
                self._truncate_metrics(start)
            summary = self._loop(job, dataset, start, resume_from)
        finally:
            job.close()
        dist.shutdown()
        if dist.is_main:
            atomic_write_json(self.folder / "train_summary.json", summary)
        return summary

    def _truncate_metrics(self, start: int) -> None:
        """Drop metrics lines after the checkpoint we resume from: they will be logged again."""
        path = self.folder / "metrics.jsonl"
        if path.exists():
            kept = [ln for ln in path.read_text().splitlines() if ln and json.loads(ln)["step"] <= start]
            atomic_write_text(path, "".join(ln + "\n" for ln in kept))  # a kill keeps the old lines

    def _loop(self, job: TrainingStep, dataset, start: int, last: Path | None) -> dict:
        cfg, dist = self.cfg, self.dist
        sampler = StepSampler(len(dataset), cfg.batch_size, cfg.steps, start, cfg.seed, dist.rank, dist.world_size)
        loader = torch.utils.data.DataLoader(
            dataset, batch_sampler=sampler, num_workers=self.loader_workers,
            persistent_workers=self.loader_workers > 0,
            generator=torch.Generator().manual_seed(cfg.seed),  # its worker seeds; the torch RNG stays untouched
        )
        bar = None
        if cfg.progress and dist.is_main:
            from tqdm import tqdm

            bar = tqdm(total=cfg.steps, initial=start, desc=self.desc, unit="step", dynamic_ncols=True)
        generator = torch.Generator(device=self.device)
        values: dict[str, float] = {}
        done = start
        t0, cpu0 = time.perf_counter(), time.process_time()
        try:
            for index, batch in zip(range(start, cfg.steps), loader):
                generator.manual_seed(step_seed(cfg.seed, index, dist.rank))
                step = Step(index, to_device(batch, self.device), sampler.indices(index), generator)
                values, grad_norm = self._update(job, step, last)
                done = step.done
                if dist.is_main:
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix({k: f"{v:.3g}" for k, v in values.items()
                                         if self.postfix is None or k in self.postfix})
                    last = self._log_and_save(job, step, values, grad_norm, time.perf_counter() - t0, last)
                dist.barrier_if_needed(done, cfg.checkpoint_every, cfg.steps)
        finally:
            if bar is not None:
                bar.close()
        wall, cpu, n = time.perf_counter() - t0, time.process_time() - cpu0, done - start
        summary = {
            "run": str(self.folder), "steps": done, "steps_this_call": n, "wall_s": wall,
            "world_size": dist.world_size, "s_per_step": wall / max(1, n),
            # CPU seconds of this process per step: the cost on an unloaded machine, whatever the load
            "cpu_s_per_step": cpu / max(1, n),
            "final": values, "checkpoint": str(last) if last else None,
        }
        if self.batch_unit:
            summary[f"{self.batch_unit}_per_s"] = n * cfg.batch_size * dist.world_size / wall if wall > 0 else 0.0
        return summary

    def _update(self, job: TrainingStep, step: Step, last: Path | None) -> tuple[dict[str, float], float]:
        """One optimisation step: the command's loss, refused when not finite (nothing is saved),
        then backward, gradient clipping, the optimizer and scheduler steps; (values, grad norm)."""
        total, terms = job.loss(step)
        values = {"total": float(total.detach()), **{k: float(v.detach()) for k, v in terms.items()}}
        bad = [k for k, v in values.items() if not math.isfinite(v)]
        if bad:
            raise TrainingError(
                f"non-finite loss at step {step.done}: {', '.join(f'{k} = {values[k]}' for k in bad)}; "
                f"stopped without saving; the last good checkpoint is {last or 'none (no checkpoint yet)'}"
            )
        job.optimizer.zero_grad(set_to_none=True)
        total.backward()
        grad_norm = float(torch.nn.utils.clip_grad_norm_(job.params, job.grad_clip))
        job.optimizer.step()
        job.scheduler.step()
        job.after_update(step)
        return values, grad_norm

    def _log_and_save(
        self, job: TrainingStep, step: Step, values: dict, grad_norm: float, elapsed: float, last: Path | None,
    ) -> Path | None:
        """Rank 0 after a step: its metrics line and, when due, its checkpoint (then latest.json,
        then pruning to the newest keep_checkpoints); returns the newest checkpoint."""
        cfg, done = self.cfg, step.done
        contents = job.checkpoint(step) if done % cfg.checkpoint_every == 0 or done == cfg.steps else None
        extra = contents.metrics if contents is not None else {}
        record = None
        if done % cfg.log_every == 0 or done == cfg.steps:
            record = {"step": done, "lr": job.scheduler.get_last_lr()[0], "grad_norm": grad_norm,
                      "elapsed_s": elapsed, **values, **extra}
        elif extra:  # a checkpoint's own metrics (train-vae's calibration) on a step off log_every
            record = {"step": done, **values, **extra}
        if record is not None:
            with open(self.folder / "metrics.jsonl", "a") as f:
                f.write(json.dumps(record) + "\n")
        if contents is None:
            return last

        def write(tmp: Path) -> None:
            contents.write(tmp)
            write_training_state(tmp, job.optimizer, job.scheduler, done, {"seed": cfg.seed, **contents.state},
                                 contents.tensors)

        folder = write_step_folder(self.folder, done, write, cfg.keep_checkpoints)
        job.saved(step, folder)
        return folder
