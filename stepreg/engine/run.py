"""Running a training program (docs/programs.md, "Train"): this process's place in a
``torchrun`` run (:class:`Processes`), how it stops (:class:`StopFlag`), how it resumes
(:class:`ResumeRules`, :func:`~stepreg.engine.recipe.fast_forward`), and the whole run with checkpoints, validation
and exit statuses (:class:`TrainingRun`; what it reports: :mod:`stepreg.engine.progress`)."""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Set, Tuple, Union

import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import Dataset

from .config import TrainConfig
from .data import StepBatchSampler, UnreadableSample
from .evaluate import evaluate
from .fit import fit
from .outputs import EXIT_USAGE, UserError, write_json
from .progress import Progress
from .recipe import build_optimizer, fast_forward, freeze_bn, make_scaler, select_device
from .state import (_plain, load_training_checkpoint, parameter_digest, restore_training_state, save_checkpoint,
                    training_state)
from .step import NonFiniteLossError, StepResult

__all__ = ["EXIT_NONFINITE", "EXIT_SIGINT", "EXIT_SIGTERM", "Processes", "StopFlag", "ResumeRules", "RunOptions",
           "TrainingRun"]

#: Exit statuses: a non-finite loss, SIGINT, SIGTERM.
EXIT_NONFINITE, EXIT_SIGINT, EXIT_SIGTERM = 3, 130, 143


class Processes:
    """This process's place in the run: ``world`` processes, this one ``rank``
    (``local_rank`` on its machine; ``main`` for rank 0) on ``device`` (CUDA device
    ``local_rank`` when ``device_choice`` resolves to CUDA). Raises ``ValueError`` when
    the device cannot run (:func:`~stepreg.engine.recipe.select_device`)."""

    def __init__(self, device_choice: str = "auto", amp: str = "off") -> None:
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        cuda = select_device(device_choice, amp=amp).type == "cuda"
        self.device = torch.device(f"cuda:{self.local_rank}" if cuda else "cpu")
        if cuda:
            torch.cuda.set_device(self.device)
        self.main = self.rank == 0

    def start(self) -> None:
        """Join the process group (``env://``) when the run has several processes."""
        if self.world > 1 and not dist.is_initialized():
            dist.init_process_group("nccl" if self.device.type == "cuda" else "gloo", init_method="env://")

    def close(self, clean: bool = True) -> None:
        """Leave the process group; ``clean``: after a barrier (every rank finished
        its last collective; a rank that leaves early aborts the others at exit)."""
        if dist.is_initialized():
            if clean:
                dist.barrier()
            dist.destroy_process_group()

    def say(self, text: str) -> None:
        """Print ``text`` on the main process only."""
        if self.main:
            print(text, flush=True)


class StopFlag:
    """SIGINT / SIGTERM set :attr:`signum` (a line on stderr says a checkpoint follows);
    a second signal raises ``KeyboardInterrupt`` at once. Calling the flag says whether
    a stop was asked for (what :func:`~stepreg.engine.fit` polls). :meth:`install` takes
    the two signals (main thread only), :meth:`uninstall` gives them back."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.signum: Optional[int] = None
        self._previous: Dict[int, Any] = {}

    def install(self) -> "StopFlag":
        for sig in self.SIGNALS:
            self._previous.setdefault(sig, signal.getsignal(sig))
            signal.signal(sig, self._handle)
        return self

    def uninstall(self) -> None:
        """Put back the handlers :meth:`install` replaced (idempotent)."""
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}

    def __call__(self) -> bool:
        return self.signum is not None

    @property
    def exit_status(self) -> int:
        """:data:`EXIT_SIGINT` (130) after Ctrl-C, :data:`EXIT_SIGTERM` (143) after SIGTERM."""
        return EXIT_SIGINT if self.signum == signal.SIGINT else EXIT_SIGTERM

    def _handle(self, signum, _frame) -> None:
        if self.signum is not None:
            signal.signal(signal.SIGINT, signal.default_int_handler)
            raise KeyboardInterrupt
        self.signum = signum
        print(f"\n{signal.Signals(signum).name}: saving a checkpoint after this step (again to abort)",
              file=sys.stderr, flush=True)


_UNSET = object()


def _fits(action: argparse.Action, value: Any) -> bool:
    """Whether ``value`` (from a saved config) is something the flag of ``action`` could have parsed."""
    if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction)):
        return isinstance(value, bool)
    if value is None:
        return action.default is None
    many = action.nargs not in (None, "?")
    if many and (not isinstance(value, list) or not value
                 or (isinstance(action.nargs, int) and len(value) != action.nargs)):  # "crop": [32] for --crop H W
        return False
    kind = action.type or str
    types = {float: (int, float), int: int, str: str}.get(kind, object)
    return all(not isinstance(v, bool) and isinstance(v, types) and (kind is not float or math.isfinite(v))
               and (action.choices is None or v in action.choices) for v in (value if many else [value]))


@dataclass(frozen=True)
class ResumeRules:
    """How a resumed run takes its settings from the ones it saved.

    Attributes:
        may_change: settings a flag given again may change (they leave the run the same,
            or extend it).
        ignored: settings never taken from the saved ones.
        defaults: the value of a setting added later, for a run saved without it.
        command: the command that continues a run as it was (said when one is refused).
    """

    may_change: Tuple[str, ...] = ()
    ignored: Tuple[str, ...] = ()
    defaults: Mapping[str, Any] = field(default_factory=dict)
    command: str = "--out DIR --resume"

    @staticmethod
    def parse_args(parser: argparse.ArgumentParser, argv: Optional[Sequence[str]] = None
                   ) -> Tuple[argparse.Namespace, Set[str]]:
        """``(args, given)``: ``parser.parse_args(argv)`` and the names of the options
        given on the command line (rather than left at their defaults)."""
        args = parser.parse_args(argv)
        # parsed again into a namespace that already holds every name, so argparse
        # fills in no default: what is still _UNSET was not on the command line
        marked = parser.parse_args(argv, namespace=argparse.Namespace(**dict.fromkeys(vars(args), _UNSET)))
        return args, {name for name, value in vars(marked).items() if value is not _UNSET}

    def apply(self, args: argparse.Namespace, given: Set[str], saved: Mapping[str, Any],
              parser: Optional[argparse.ArgumentParser] = None) -> None:
        """Take the saved settings into ``args``. A setting given on the command line
        keeps its new value if it is in ``may_change`` and must equal the saved one
        otherwise. With ``parser``, every saved value taken must be one its flag could
        have parsed.

        Raises:
            ValueError: naming every setting whose new value would make it another run,
                or a saved value no flag could have given (a damaged config).
        """
        if not isinstance(saved, Mapping):
            raise ValueError(f"its saved config is not a dict of settings (got {type(saved).__name__})")
        saved = {**self.defaults, **saved}
        actions = {a.dest: a for a in parser._actions} if parser is not None else {}
        refused = []
        for name, value in saved.items():
            if name in self.ignored or not hasattr(args, name):
                continue
            if name not in given:
                if name in actions and not _fits(actions[name], value):
                    flag = actions[name].option_strings[0] if actions[name].option_strings else name
                    raise ValueError(f"its saved setting {name} = {value!r} is not a valid {flag}: "
                                     "the run's config is damaged; start a new run in another --out")
                setattr(args, name, value)
            elif name not in self.may_change and _plain(getattr(args, name)) != _plain(value):
                refused.append(f"{name}: checkpoint {value!r}, now {getattr(args, name)!r}")
        if refused:
            raise ValueError("cannot resume: these settings differ from the checkpoint's and would make it a "
                             "different run: " + "; ".join(refused) + ". Leave them out to continue the run as it "
                             f"was ({self.command}), or start a new run in another --out")

    def read(self, folder: Union[str, Path], args: argparse.Namespace, given: Set[str],
             parser: argparse.ArgumentParser) -> Optional[Dict[str, Any]]:
        """Resume the run in ``folder``: its training checkpoint (None when it has saved
        none yet: then the settings come from its ``config.json``), the saved settings
        taken into ``args`` (:meth:`apply`). Raises :class:`~stepreg.engine.outputs.UserError`
        (``--resume <file>: ...``) when the folder holds no run, or the checkpoint or
        settings cannot be read or refuse the flags given."""
        ckpt_path, config_path = Path(folder) / RunOptions.CHECKPOINT, Path(folder) / RunOptions.CONFIG
        resume, source = None, ckpt_path
        try:
            if ckpt_path.exists():
                resume = load_training_checkpoint(ckpt_path)
                saved = resume.get("config", {})
            elif config_path.exists():
                source = config_path
                try:
                    saved = json.loads(config_path.read_text(encoding="utf-8"))
                except (UnicodeDecodeError, json.JSONDecodeError) as err:
                    raise ValueError(f"it is not a JSON file of settings ({err})") from None
            else:
                raise UserError(f"--resume: {folder} holds no {ckpt_path.name} and no {config_path.name}, so there is "
                                "no run to continue: start it without --resume (or check --out)")
            self.apply(args, given, saved, parser)
        except (FileNotFoundError, ValueError) as err:
            raise UserError(f"--resume {source}: {err}") from None
        return resume


@dataclass
class RunOptions:
    """Where a :class:`TrainingRun` writes (``out``: ``checkpoint.pt``, ``config.json``,
    ``log.jsonl``, ``tensorboard/``, ``model.pt``) and how often, in steps (0: never; a
    checkpoint still at the end or a stop, validation also at the start;
    ``keep_checkpoints``: ``step_NNNNNN.pt`` copies). Nothing here changes what it computes."""

    out: Path
    log_every: int = 100
    val_every: int = 1000
    ckpt_every: int = 1000
    keep_checkpoints: bool = False
    progress: str = "auto"
    tensorboard: bool = True
    valid_iters: int = 32
    val_samples: Optional[int] = None

    CHECKPOINT = "checkpoint.pt"
    CONFIG = "config.json"
    WEIGHTS = "model.pt"


class TrainingRun:
    """A training run, as ``examples/train.py`` runs it: :func:`~stepreg.engine.fit` of
    ``module`` (a :class:`~stepreg.engine.TrainingModule` on ``processes.device``) on
    ``dataset`` (a :class:`~stepreg.engine.data.TrainingSet`) with the recipe built from
    ``cfg``, checkpoints, validation on ``val_set``, progress and signals. ``settings``:
    the run's settings as JSON (``config.json`` and every checkpoint's ``config``).
    Build it, :meth:`restore` a checkpoint to resume, :meth:`prepare`, then :meth:`run`.

    Raises ``ValueError`` for a dataset smaller than the batch, or a batch that the
    processes cannot split.
    """

    def __init__(self, module: nn.Module, dataset: Dataset, cfg: TrainConfig, options: RunOptions, *,
                 settings: Mapping[str, Any], processes: Optional[Processes] = None,
                 val_set: Optional[Dataset] = None) -> None:
        self.module, self.dataset, self.cfg, self.options = module, dataset, cfg, options
        self.settings = dict(settings)
        self.processes = processes or Processes("auto", cfg.amp)
        self.val_set = val_set
        self.out = Path(options.out)
        self.checkpoint_path = self.out / options.CHECKPOINT
        self.sampler = StepBatchSampler(len(dataset), cfg.batch_size, seed=cfg.seed, num_steps=cfg.steps,
                                        rank=self.processes.rank, world_size=self.processes.world)
        self.optimizer, self.scheduler = build_optimizer(module.parameters(), cfg.lr, cfg.steps,
                                                         weight_decay=cfg.weight_decay, warmup=cfg.warmup,
                                                         extra_steps=cfg.extra_steps)
        self.scaler = make_scaler(self.processes.device, cfg.amp)
        self.start = 0
        self.progress: Optional[Progress] = None

    @property
    def model(self) -> nn.Module:
        return self.module.model

    def restore(self, checkpoint: Mapping[str, Any]) -> int:
        """Continue from a training checkpoint; returns its step. When it planned another
        number of steps and stopped short of ``cfg.steps``, the scheduler keeps the new plan,
        fast-forwarded to the checkpoint's step. Raises ``ValueError`` (nothing changed)
        when the checkpoint does not fit (:func:`~stepreg.engine.state.restore_training_state`)."""
        steps = self.cfg.steps
        planned = int(checkpoint.get("config", {}).get("steps", steps))
        replan = planned != steps and int(checkpoint["step"]) < steps
        if replan:  # keep the scheduler just built for the new total, not the saved one
            checkpoint = {**checkpoint, "scheduler": self.scheduler.state_dict()}
        self.start = start = restore_training_state(checkpoint, model=self.model, optimizer=self.optimizer,
                                                    scheduler=self.scheduler, scaler=self.scaler)
        if replan:
            old_lr = self.optimizer.param_groups[0]["lr"]
            fast_forward(self.scheduler, start)
            self.processes.say(f"--steps {planned} -> {steps}: OneCycleLR re-planned for {steps} steps and "
                               f"fast-forwarded to step {start}: lr {old_lr:.3e} -> "
                               f"{self.optimizer.param_groups[0]['lr']:.3e}")
        return start

    def save(self, step: int) -> None:
        """The training state at ``step`` to ``checkpoint.pt`` (main process only)."""
        if not self.processes.main:
            return
        state = training_state(model=self.model, optimizer=self.optimizer, scheduler=self.scheduler,
                               scaler=self.scaler, step=step, data={**self.sampler.state_dict(), "step": step},
                               config=self.settings)
        save_checkpoint(self.checkpoint_path, **state)
        if self.options.keep_checkpoints:
            save_checkpoint(self.out / f"step_{step:06d}.pt", **state)

    def validate(self, step: int) -> None:
        """Metrics on the validation items: a line, ``log.jsonl``, TensorBoard (main process only)."""
        if not self.processes.main or self.val_set is None:
            return
        res = evaluate(self.model, self.val_set, iters=self.options.valid_iters, device=self.processes.device,
                       amp=self.cfg.amp, max_samples=self.options.val_samples)
        m, shown = res.metrics, ("px/epe", "px/bad1", "px/bad2", "px/bad3")
        self.progress.line(f"val    {step:>7d} | EPE {m['px/epe']:.3f} | >1px {m['px/bad1']:.2f}% | "
                           f">2px {m['px/bad2']:.2f}% | >3px {m['px/bad3']:.2f}% | {res.num_samples} samples")
        self.progress.record({"step": step, "val": {k: m[k] for k in (*shown, "px/d1")}})
        self.progress.scalars("val", {k[len("px/"):]: m[k] for k in shown}, step)

    def prepare(self) -> None:
        """Train mode with frozen BatchNorm, the batch stream at the start step, and
        ``config.json`` written in ``options.out`` (made if missing; main process):
        what comes before :meth:`run`."""
        self.model.train()
        freeze_bn(self.model)
        self.sampler.start_step = self.start
        if self.processes.main:
            self.out.mkdir(parents=True, exist_ok=True)
            write_json(self.out / self.options.CONFIG, self.settings)

    def run(self, hooks: Sequence[Any] = ()) -> int:
        """Train from the start step to ``cfg.steps``, with SIGINT / SIGTERM this run's
        (:class:`StopFlag`) until it returns, and ``hooks`` called after the run's own.
        Returns the exit status: 0 done (``model.pt`` written), :data:`EXIT_NONFINITE`
        (the last good checkpoint kept), 2 when a training item cannot be read,
        :data:`EXIT_SIGINT` / :data:`EXIT_SIGTERM` (a checkpoint saved), 1 when the DDP
        ranks' parameters differ."""
        stop = StopFlag().install()
        try:
            return self._run(stop, hooks)
        finally:
            stop.uninstall()

    def _run(self, stop: StopFlag, hooks: Sequence[Any]) -> int:
        procs, opts, start, steps = self.processes, self.options, self.start, self.cfg.steps
        net = self.module
        if procs.world > 1:
            from torch.nn.parallel import DistributedDataParallel as DDP

            net = DDP(self.module, device_ids=[procs.device.index] if procs.device.type == "cuda" else None,
                      find_unused_parameters=True)
        if start:
            procs.say(f"resumed from {self.checkpoint_path} at step {start}")
        if start >= steps:
            procs.say(f"nothing to do: the checkpoint is at step {start} of {steps}")
            return 0
        report = self.progress = Progress(steps, start=start, every=opts.log_every, show=opts.progress,
                                          folder=self.out, tensorboard=opts.tensorboard, enabled=procs.main)
        state = {"step": start, "saved": start, "validated": start, "unreadable": 0}

        def after_step(step: int, result: StepResult) -> None:
            state["step"] = step
            for message in result.unreadable:  # replaced items (--skip-unreadable): each named, all counted
                state["unreadable"] += 1
                report.line(f"skipped an unreadable training item at step {step}: {message}")
                report.record({"step": step, "unreadable": message})
            report(step, result)
            if opts.ckpt_every and step % opts.ckpt_every == 0:
                self.save(step)
                state["saved"] = step
            if opts.val_every and step % opts.val_every == 0:
                self.validate(step)
                state["validated"] = step

        try:
            if opts.val_every and start == 0:
                self.validate(0)  # the starting point, for comparison
            fit(self.module, self.dataset, self.cfg, device=procs.device, optimizer=self.optimizer,
                scheduler=self.scheduler, scaler=self.scaler, sampler=self.sampler, net=net,
                hooks=[after_step, *hooks], stop=stop)
        except NonFiniteLossError as err:
            report.close()
            kept = (f"the last good checkpoint is {self.checkpoint_path} (step {state['saved']})"
                    if self.checkpoint_path.exists() else "no checkpoint was written")
            print(f"error: {err} at step {state['step'] + 1}; stopped without saving: {kept}. Lower --lr, check the "
                  "data, or pass --skip-nonfinite to skip such steps.", file=sys.stderr, flush=True)
            return EXIT_NONFINITE
        except UnreadableSample as err:  # the model is sound: its state at the last step is kept
            report.close()
            if state["saved"] != state["step"]:
                self.save(state["step"])
                state["saved"] = state["step"]
            kept = (f"the last checkpoint is {self.checkpoint_path} (step {state['saved']})"
                    if self.checkpoint_path.exists() else "no checkpoint was written")
            print(f"error: cannot read an item at step {state['step'] + 1}: {err}; stopped: {kept}. Replace "
                  "the file and continue with --resume, or pass --skip-unreadable to train on without such items "
                  "(each named, all counted).", file=sys.stderr, flush=True)
            return EXIT_USAGE
        step = state["step"]
        if state["saved"] != step:
            self.save(step)
        if stop() and step < steps:
            report.close()
            procs.say(f"interrupted at step {step}: checkpoint {self.checkpoint_path}; continue with --resume")
            return stop.exit_status
        if opts.val_every and state["validated"] != step:
            self.validate(step)
        report.close()
        if procs.world > 1:
            digests: List[Optional[str]] = [None] * procs.world
            dist.all_gather_object(digests, parameter_digest(self.model))
            if len(set(digests)) != 1:
                print(f"error: parameters differ between ranks: {digests}", file=sys.stderr)
                return 1
            procs.say(f"parameters identical on all {procs.world} ranks (sha256 {digests[0][:16]})")
        weights = self.out / opts.WEIGHTS
        if procs.main:  # the finished model alone, as upstream's final .pth: for predict, evaluate, pseudo labels
            save_checkpoint(weights, model=self.model.state_dict(), config=self.settings, step=step)
        skipped = f"; {state['unreadable']} unreadable items skipped (named above)" if state["unreadable"] else ""
        procs.say(f"done: {step - start} steps in {report.seconds:.1f} s; checkpoint {self.checkpoint_path}, "
                  f"weights {weights}{skipped}")
        return 0
