"""The online learner: riav-finetune's self-supervised step on recent keyframes, beside a running predictor.

    learner = OnlineLearner(model, AdaptConfig(enabled=True, checkpoint="adapted.pt"), log=logger.warning)
    learner.start(should_yield=lambda: a_keyframe_is_waiting())       # background thread (node)
    ...                                                                # on the inference thread, per keyframe:
    learner.slot.apply_if_newer(model)                                 #   before predicting: adopted weights
    depth = model(...)
    learner.observe(images, intrinsics, cam_to_world)                  #   after: the views go to the buffer
    ...
    learner.close()                                                    # stop, save the adopted weights

    learner.observe(...); learner.step_now()                           # riav-replay --adapt: synchronous

Training: a copy of the predicting model's weights learns with FinetuneTrainer's own optimiser step (the
photometric SSIM+L1 objective with the per-pixel minimum over measurement frames, auto-masking, edge-aware
smoothness, the pose net trained by the same signal; F-Net frozen with its BatchNorm statistics, AdamW at
FinetuneConfig's rate, gradient clipping, a non-finite step skipped) on one buffered prediction per step.

Adoption: every `validate_every` steps the learner's weights, the weights in use and the start weights are
scored on the same held-out predictions (mean minimum reprojection error of the final depth, riav-finetune's
score without ground truth). The learner's weights are published to `slot` only when their score is finite
and no worse than both (`adopts`), so the predictor never runs weights that validate worse than what it ran
before or than the start. Each weight set's per-sample scores are cached (held-out samples never change),
so a validation scores only the learner's weights anew.

Faults: an exception in a step, a validation or a save is counted (`errors`, `save_errors`), reported through
`log` and learning restarts from the weights in use with a fresh optimiser; the thread never ends on one.

Yielding and threads: the learner thread steps only while `should_yield()` is False, checked before every
step and at every top block of its forward pass, where a step is abandoned (`yielded`; its backward pass, once
begun, finishes), so on a CPU inference keeps the cores it needs. torch's intra-op thread
count lives in each thread under the OpenMP backend of the pip wheels: with `threads` > 0 the learner thread
sets its own count, and puts the process default back for threads started later, so inference keeps its
count. On a GPU the caller may pass a `should_yield` that never yields: the learner then runs beside inference.

Determinism: each step seeds Python's and torch's CPU generators from (seed, step) and puts them back after,
and samples are drawn with the learner's own generator, so `step_now` after the same observations gives
bit-identical weights on the same machine. In the background thread what a step sees depends on timing.
"""
from __future__ import annotations

import contextlib
import copy
import logging
import math
import os
import random
import threading
import time
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np
import torch
from torch import nn

from riav_core.text import clip_repr, first_line
from riav_core.train.finetune import UNBOUNDED_STEPS, FinetuneConfig, FinetuneTrainer, train_mode_except_frozen
from riav_core.train.self_supervised import SelfSupervisedConfig, validation_photometric_error
from riav_core.adapt.buffer import AdaptationBuffer, AdaptSample, make_sample
from riav_core.adapt.config import AdaptConfig
from riav_core.adapt.persist import is_adaptation_checkpoint, load_adaptation_checkpoint, save_adaptation_checkpoint
from riav_core.adapt.slot import WeightsSlot

__all__ = ["OnlineLearner", "Scorer", "adopts", "photometric_scorer"]

#: scorer(model, samples) -> one score per sample, lower is better (the model is in eval mode, no grad).
Scorer = Callable[[nn.Module, Sequence[AdaptSample]], Sequence[float]]
_START = "start"
_RESUMED = "resumed"
#: How long the learner thread sleeps while it has nothing to do (paused, yielding, empty buffer).
_IDLE_WAIT_S = 0.02
_log = logging.getLogger(__name__)


def adopts(candidate: float, in_use: float, start: float) -> bool:
    """Whether weights validating at `candidate` replace those in use (lower is better): only a finite score
    no worse than the weights in use and no worse than the start weights, all on the same held-out samples."""
    return all(math.isfinite(v) for v in (candidate, in_use, start)) and candidate <= in_use and candidate <= start


def photometric_scorer(iters: int, depth_range: tuple[float, float]) -> Scorer:
    """Per sample: the mean minimum reprojection error of the final depth (validation_photometric_error)."""
    def score(model: nn.Module, samples: Sequence[AdaptSample]) -> list[float]:
        device = next(model.parameters()).device
        scores = []
        with torch.no_grad():
            for sample in samples:
                batch = sample.batch(device)
                out = model(batch["images"], batch["intrinsics"], batch["cam_to_world"], iters=iters,
                            depth_range=depth_range)
                scores.append(validation_photometric_error(out, batch))
        return scores
    return score


class _Yielded(Exception):
    """Raised inside the learner's forward pass when inference needs the CPU: the step is abandoned."""


class _YieldSwitch:
    """The learner model's forward pre-hook: while `armed`, raises _Yielded when `should_yield()` says so.

    Shared, not copied, by a deepcopy of the model (it holds the learner's callback, not weights)."""

    def __init__(self) -> None:
        self.armed = False
        self.should_yield: Callable[[], bool] = lambda: False

    def __call__(self, module: nn.Module, inputs: Any) -> None:
        if self.armed and self.should_yield():
            raise _Yielded()

    def __deepcopy__(self, memo: dict) -> "_YieldSwitch":
        return self


class _StepEngine(FinetuneTrainer):
    """FinetuneTrainer's optimiser step on a model in memory: its objective, freezing, BatchNorm mode,
    learning rate and gradient clipping, without its run machinery.

    Trainer.__init__ is deliberately not called: it creates out_dir, seeds the process's generators and sets
    the process's thread count, none of which a running node may have done to it. These are the attributes
    train_step, _loss, _optimise and _freeze read.
    """

    def __init__(self, model: nn.Module, config: FinetuneConfig, device: torch.device) -> None:  # noqa: D107
        self.config = config
        self.model = self.net = model
        self.device = device
        self.distributed, self.rank = False, 0
        self.supervised = False
        self.self_supervised_config = SelfSupervisedConfig(smoothness_weight=config.smoothness_weight)
        self.step = 0
        self.optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
        self._freeze()


def _clone(state: Mapping[str, torch.Tensor], device: torch.device | str | None = None) -> dict[str, torch.Tensor]:
    return {k: v.detach().to(device if device is not None else v.device, copy=True) for k, v in state.items()}


def _mean(scores: Sequence[float]) -> float:
    finite = [s for s in scores if math.isfinite(s)]
    return float(np.mean(finite)) if finite else math.nan


@contextlib.contextmanager
def _seeded(seed: int) -> Iterator[None]:
    """Python's and torch's CPU generators seeded with `seed` inside, put back as they were after."""
    saved = random.getstate()
    try:
        with torch.random.fork_rng(devices=[]):
            random.seed(seed)
            torch.default_generator.manual_seed(seed)  # the CPU generator only: CUDA's are not forked
            yield
    finally:
        random.setstate(saved)


@contextlib.contextmanager
def _thread_count(count: int) -> Iterator[None]:
    """torch's CPU thread count `count` on this thread inside (0: unchanged), the previous one after."""
    if not count:
        yield
        return
    previous = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _set_process_default_threads(count: int) -> None:
    """Set the count threads started from now on take, leaving the calling thread's own: torch.set_num_threads
    sets both the calling thread's count and that default, so a short-lived thread of its own calls it."""
    helper = threading.Thread(target=torch.set_num_threads, args=(count,), name="riav-adapt-threads")
    helper.start()
    helper.join()


class OnlineLearner:
    """Owns the buffer, a training copy of the weights, the slot the predictor reads and the learner thread."""

    def __init__(self, model: nn.Module, config: AdaptConfig = AdaptConfig(), *,
                 buffer: AdaptationBuffer | None = None, log: Callable[[str], None] | None = None,
                 scorer: Scorer | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        """`model`: the predicting model at its start weights (copied, never trained or read again)."""
        self.config = config
        self.buffer = buffer if buffer is not None else AdaptationBuffer.from_config(config)
        self.slot = WeightsSlot()
        self._log = log if log is not None else _log.warning
        self._clock = clock
        self.device = next(model.parameters()).device
        self.model_config = model.config
        depth_range = model.config.trained_depth_range
        self._scorer = scorer if scorer is not None else photometric_scorer(config.iters, depth_range)
        self._finetune_config = FinetuneConfig(
            variant=model.config.variant, lr=config.lr, trainable=config.trainable, iters=config.iters,
            val_iters=config.iters, min_depth=depth_range[0], max_depth=depth_range[1], steps=UNBOUNDED_STEPS,
            device=str(self.device), seed=config.seed)
        self._start_state = _clone(model.state_dict(), "cpu")
        self.model = copy.deepcopy(model).float().to(self.device)     # the weights that learn
        self._scratch = copy.deepcopy(self.model).eval()               # scores the start and in-use weights
        self._scratch.requires_grad_(False)
        self._engine = _StepEngine(self.model, self._finetune_config, self.device)
        self._rng = np.random.default_rng(config.seed)
        # What the predictor uses: "start", "resumed" or the slot version it was adopted as; scores per sample.
        self._in_use_key: str | int = _START
        self._scores: dict[str | int, dict[int, float]] = {}
        self._generation = 0            # bumped by reset(): a step begun before it must not be adopted
        self._model_generation = 0      # the generation the learner's weights belong to
        self._step_lock = threading.Lock()       # one step at a time (thread or step_now)
        self._state_lock = threading.RLock()     # what is in use, adoption, reset
        self._save_lock = threading.Lock()
        self._changes = 0               # changes of the weights in use; saved up to `_saved_change`
        self._saved_change = 0
        self._failed_change = -1        # a save that failed is retried at the next change or at close
        self._owns_checkpoint = False
        self._paused = not config.enabled
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._should_yield: Callable[[], bool] = lambda: False
        self._yield_switch = _YieldSwitch()  # armed in background steps: a forward under way is abandoned
        for name, module in self.model.named_modules():  # the top blocks: checked many times per forward
            if name and name.count(".") <= 1:
                module.register_forward_pre_hook(self._yield_switch)
        self.steps = self.errors = self.save_errors = self.rejected = self.yielded = 0
        self.swaps = self.validations = self.resets = self.skipped_nonfinite = 0
        self.last_error = ""
        self.last_swap_time: float | None = None
        self.validation_start = self.validation_now = self.validation_candidate = math.nan
        self.learner_threads = 0        # torch's thread count as measured in the learner thread
        self.resumed_from = ""
        if config.checkpoint and config.resume and os.path.lexists(config.checkpoint):
            self._resume(config.checkpoint)

    # -- checkpoint -------------------------------------------------------------------------------------
    def _resume(self, path: str) -> None:
        try:
            state = load_adaptation_checkpoint(path, self.model)
        except Exception as err:  # noqa: BLE001 - a bad file must not stop the node: it starts from its weights
            self._report(f"adaptation: not resuming from {clip_repr(path)}: {type(err).__name__}: "
                         f"{first_line(err)}; learning starts from the start weights")
            return
        self.model.load_state_dict(state)
        self._engine = _StepEngine(self.model, self._finetune_config, self.device)
        self.slot.publish(_clone(state, self.device))
        self._in_use_key = _RESUMED
        self._owns_checkpoint = True
        self.resumed_from = path

    def _in_use_state(self) -> Mapping[str, torch.Tensor]:
        return self.slot.current()[1] or self._start_state

    def save_adopted(self, path: str | os.PathLike | None = None) -> bool:
        """Write the weights in use to `path` (default: config.checkpoint) atomically; True when written.

        Refused (logged, counted in save_errors, False) when the path holds a file adaptation did not write."""
        path = str(path if path is not None else self.config.checkpoint)
        if not path:
            return False
        with self._save_lock:
            with self._state_lock:
                state, change = self._in_use_state(), self._changes
            own = path == self.config.checkpoint and self._owns_checkpoint
            try:
                if not own and os.path.lexists(path) and not is_adaptation_checkpoint(path):
                    raise FileExistsError(f"{clip_repr(path)} holds a file online adaptation did not write; "
                                          "not replacing it (choose another adapt_checkpoint)")
                save_adaptation_checkpoint(state, self.model_config, path, self._details())
            except Exception as err:  # noqa: BLE001 - a full disk must not stop learning or the node
                self.save_errors += 1
                self._failed_change = change
                self._report(f"adaptation: could not save the adopted weights: {type(err).__name__}: "
                             f"{first_line(err)}")
                return False
            if path == self.config.checkpoint:
                self._owns_checkpoint = True
                self._saved_change = change
            return True

    def _details(self) -> dict[str, Any]:
        return {"steps": self.steps, "swaps": self.swaps, "resets": self.resets,
                "validation_start": self.validation_start, "validation_now": self.validation_now,
                "in_use": str(self._in_use_key), "resumed_from": self.resumed_from}

    def _save_if_changed(self, force: bool = False) -> None:
        change = self._changes
        if self.config.checkpoint and change != self._saved_change and (force or change != self._failed_change):
            self.save_adopted()

    # -- inputs and controls ----------------------------------------------------------------------------
    def observe(self, images: Any, intrinsics: Any, cam_to_world: Any) -> bool:
        """Buffer one keyframe prediction's views (reference first; see make_sample). Never raises: a bad
        sample is counted in `rejected` and logged. True when it was kept."""
        try:
            self.buffer.add(make_sample(images, intrinsics, cam_to_world))
        except ValueError as err:
            self.rejected += 1
            self._report(f"adaptation: keyframe not buffered: {first_line(err)}")
            return False
        self._wake.set()
        return True

    @property
    def paused(self) -> bool:
        return self._paused

    def set_paused(self, paused: bool) -> None:
        """Pause (runtime adapt false) or resume learning; the adopted weights stay in use either way."""
        self._paused = bool(paused)
        self._wake.set()

    def reset(self) -> None:
        """Return the weights in use and the learner's weights to the start weights (adapt_reset).

        The predictor gets them at its next apply_if_newer; a step under way is not adopted; the checkpoint
        is rewritten with them at the next save (so a restart does not bring back what was reset)."""
        with self._state_lock:
            self._generation += 1
            self.slot.publish(_clone(self._start_state, self.device))
            self._in_use_key = _START
            self._changes += 1
            self.resets += 1
        if self._step_lock.acquire(blocking=False):  # no step running: the learner's weights go back now
            try:
                self._sync_generation()
            finally:
                self._step_lock.release()
        self._wake.set()

    def _sync_generation(self) -> None:
        """Bring the learner's weights to the last reset's start weights (call holding _step_lock)."""
        if self._model_generation != self._generation:
            self._restart(self._start_state)
            self._model_generation = self._generation

    def _restart(self, state: Mapping[str, torch.Tensor]) -> None:
        """The learner's weights = `state`, with a fresh optimiser (after a reset or a fault)."""
        with torch.no_grad():
            self.model.load_state_dict(state)
        self._engine = _StepEngine(self.model, self._finetune_config, self.device)

    # -- learning -------------------------------------------------------------------------------------
    def step_now(self, steps: int | None = None) -> int:
        """Run `steps` (default config.steps_per_keyframe) learner steps on this thread, unless paused;
        returns how many trained. Synchronous mode: no thread, deterministic for a seed."""
        if self._paused:
            return 0
        done = 0
        with _thread_count(self.config.threads):
            for _ in range(self.config.steps_per_keyframe if steps is None else steps):
                done += self._one_step()
        return done

    def _one_step(self) -> int:
        """One training step (and the validation it is due for, and the save after a swap); 1 if it trained."""
        with self._step_lock:
            try:
                self._sync_generation()
                sample = self.buffer.pick(self._rng)
                if sample is None:
                    return 0
                generation = self._model_generation
                with _seeded(self.config.seed * 1_000_003 + self.steps):
                    self._yield_switch.armed = threading.current_thread() is self._thread
                    try:
                        row = self._engine.train_step(sample.batch(self.device))
                    finally:
                        self._yield_switch.armed = False
                self.steps += 1
                self.skipped_nonfinite += int(bool(row.get("skipped_nonfinite")))
                if self.steps % self.config.validate_every == 0:
                    self._validate(generation)
            except _Yielded:  # inference needs the CPU: nothing was applied, the next step starts afresh
                self.yielded += 1
                return 0
            except Exception as err:  # noqa: BLE001 - counted and reported; learning goes on from the weights in use
                self.errors += 1
                self.last_error = f"{type(err).__name__}: {first_line(err)}"
                self._report(f"adaptation: learner step failed ({self.last_error}); restarting from the weights in use")
                with self._state_lock:
                    state = self._in_use_state()
                self._restart(state)
                return 0
        self._save_if_changed()
        return 1

    def _scored(self, key: str | int, state: Mapping[str, torch.Tensor] | None,
                samples: Sequence[AdaptSample]) -> list[float]:
        """Scores of the weights `key` on `samples`, scoring (on the scratch model) only the uncached ones."""
        cache = self._scores.setdefault(key, {})
        missing = [s for s in samples if s.serial not in cache]
        if missing:
            self._scratch.load_state_dict(state if state is not None else self._start_state)
            cache.update(zip([s.serial for s in missing], (float(v) for v in self._scorer(self._scratch, missing))))
        return [cache[s.serial] for s in samples]

    def _validate(self, generation: int) -> None:
        holdout = self.buffer.holdout()
        if not holdout:
            return
        with self._state_lock:
            key, state = self._in_use_key, self._in_use_state()
        start = _mean(self._scored(_START, self._start_state, holdout))
        in_use = start if key == _START else _mean(self._scored(key, state, holdout))
        self.model.eval()
        try:
            candidate_scores = [float(v) for v in self._scorer(self.model, holdout)]
        finally:
            train_mode_except_frozen(self.model)
        candidate = _mean(candidate_scores)
        serials = {s.serial for s in holdout}
        with self._state_lock:
            self.validations += 1
            self.validation_candidate, self.validation_start = candidate, start
            adopted = generation == self._generation and key == self._in_use_key and adopts(candidate, in_use, start)
            if adopted:
                version = self.slot.publish(_clone(self.model.state_dict()))
                self._in_use_key = version
                self._scores[version] = dict(zip([s.serial for s in holdout], candidate_scores))
                self._changes += 1
                self.swaps += 1
                self.last_swap_time = self._clock()
            if generation == self._generation:
                self.validation_now = candidate if adopted else in_use
            for k in list(self._scores):  # only the start's and the in-use weights' scores are needed again
                if k not in (_START, self._in_use_key):
                    del self._scores[k]
                else:
                    self._scores[k] = {s: v for s, v in self._scores[k].items() if s in serials}

    # -- the learner thread ---------------------------------------------------------------------------
    def start(self, should_yield: Callable[[], bool] | None = None) -> None:
        """Start the learner thread; it trains while not paused, the buffer has samples and `should_yield()`
        (e.g. "a keyframe waits for inference") is False."""
        if self._thread is not None and self._thread.is_alive():
            return
        self._should_yield = should_yield if should_yield is not None else (lambda: False)
        self._yield_switch.should_yield = self._should_yield
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="riav-adapt-learner", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        if self.config.threads:
            default = torch.get_num_threads()
            torch.set_num_threads(self.config.threads)
            _set_process_default_threads(default)
        self.learner_threads = torch.get_num_threads()
        while not self._stop.is_set():
            try:
                if self._paused or self._should_yield() or self._one_step() == 0:
                    self._wake.wait(_IDLE_WAIT_S)
                    self._wake.clear()
            except Exception as err:  # noqa: BLE001 - e.g. should_yield failing: counted, the thread goes on
                self.errors += 1
                self.last_error = f"{type(err).__name__}: {first_line(err)}"
                self._report(f"adaptation: learner thread error ({self.last_error})")
                self._stop.wait(_IDLE_WAIT_S)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def close(self, timeout: float = 30.0) -> bool:
        """Stop the learner thread (a step under way finishes) and save the weights in use if they changed
        since the last save; True when the thread has ended."""
        self._stop.set()
        self._wake.set()
        ended = True
        if self._thread is not None:
            self._thread.join(timeout)
            ended = not self._thread.is_alive()
        self._save_if_changed(force=True)
        return ended

    # -- status ---------------------------------------------------------------------------------------
    def snapshot(self) -> dict[str, Any]:
        """The adaptation status (diagnostics): counters, buffer sizes, validation scores, last swap age."""
        sizes = self.buffer.sizes()
        age = None if self.last_swap_time is None else max(0.0, self._clock() - self.last_swap_time)
        return {"steps": self.steps, "buffer": sizes["buffer"], "holdout": sizes["holdout"], "bytes": sizes["bytes"],
                "added": sizes["added"], "evicted": sizes["evicted"], "rejected": self.rejected,
                "validations": self.validations, "validation_start": self.validation_start,
                "validation_now": self.validation_now, "validation_candidate": self.validation_candidate,
                "swaps": self.swaps, "version": self.slot.version, "last_swap_age_s": age, "errors": self.errors,
                "save_errors": self.save_errors, "last_error": self.last_error, "yielded": self.yielded,
                "resets": self.resets,
                "skipped_nonfinite": self.skipped_nonfinite, "paused": self._paused, "running": self.running,
                "resumed_from": self.resumed_from}

    def _report(self, text: str) -> None:
        try:
            self._log(text)
        except Exception:  # noqa: BLE001 - a broken log callback must not take learning down with it
            _log.warning("%s", text)
