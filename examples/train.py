"""Train RAFT-Stereo or IGEV-Stereo with SR-Stereo's stepwise objective (and DAPE).

Single process (CPU or one GPU)::

    python examples/train.py --model raft_stereo --config tiny --objective ros_dcb \\
        --steps 150 --batch-size 2 --out runs/demo

Several processes (DistributedDataParallel; gloo on CPU, nccl on CUDA)::

    torchrun --nproc_per_node=2 examples/train.py ... --batch-size 8   # 4 per rank

Resume after an interruption (``python examples/train.py --out OUT --resume``):
continues from ``OUT/checkpoint.pt`` with the run's saved settings and the exact
data stream, optimizer, scheduler, scaler and RNG states. Flags given again must
match the saved ones, except those that leave the run the same (logging,
checkpoint and validation cadence, ``--num-workers``, ``--device``,
``--valid-iters``, ``--skip-nonfinite``) and ``--steps``, which extends (or
shortens) the run. Exit codes: 0 done, 2 bad arguments or data, 3 non-finite
loss (the last good checkpoint is kept), 130 interrupted (Ctrl-C, checkpoint
saved), 143 terminated (SIGTERM, checkpoint saved).

Outputs in ``OUT``: ``checkpoint.pt`` (the full training state, for ``--resume``),
``model.pt`` once the run is complete (weights and the run's config only, for
``predict.py``, ``evaluate.py`` and ``dape.py``), ``config.json``, ``log.jsonl``.

The library functions behind this program are in :mod:`stepreg.engine`.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
import sys
import time
import warnings
from pathlib import Path
from typing import Any, Dict, List, Optional, Set

import numpy as np
import torch
import torch.distributed as dist

from stepreg import engine
from stepreg.adapters import model_names, model_spec, spec_for

EXIT_USAGE, EXIT_NONFINITE, EXIT_SIGINT, EXIT_SIGTERM = 2, 3, 130, 143
CHECKPOINT = "checkpoint.pt"  # the full training state, rewritten every --ckpt-every steps (for --resume)
CONFIG = "config.json"  # the run's settings, written before its first step (--resume reads it without a checkpoint)
WEIGHTS = "model.pt"  # written once the run is complete: weights and run config only (a quarter of the size)
# With --resume every setting comes from the checkpoint's saved config. Given again on the
# command line, these may take a new value (they do not change what the run computes;
# --steps extends or shortens it); any other field must equal the saved one.
RESUME_MAY_CHANGE = ("steps", "num_workers", "device", "valid_iters", "skip_nonfinite", "log_every", "val_every",
                     "ckpt_every", "keep_checkpoints", "progress", "no_tensorboard")
# Never taken from the checkpoint: where it is and what to do with it.
RESUME_IGNORED = ("out", "resume", "overwrite")
# Fields added after checkpoints were first written: their value in an older checkpoint.
RESUME_DEFAULTS = {"edge_t": 0.25, "warmup": 0.01}
_UNSET = object()  # marks the options not given on the command line

def build_parser() -> argparse.ArgumentParser:
    objectives = "\n".join(f"  {name:<10} {text}" for name, text in engine.OBJECTIVES.items())
    epilog = (
        "objectives (--objective):\n" + objectives + "\n"
        "  m (clip-range unit) = 5 for RAFT-Stereo and 2 for IGEV-Stereo unless --m is given;\n"
        "  the paper preset uses max_disp 700 for RAFT-Stereo and 192 for IGEV-Stereo.\n\n"
        "config presets (--config): " + "; ".join(f"{name}: {', '.join(model_spec(name).presets)}"
                                                  for name in model_names()) + "\n\n"
        "DAPE fine-tuning: --dape DIR reads edge pseudo labels (PNG per sample) and adds\n"
        "stepreg.dape.edge_aware_loss on init + predictions; the low-resolution clip term is\n"
        "switched off (config.low_res=False) as the authors do. --sparsify thins the ground\n"
        "truth with stepreg.dape.sparsify ('fixed': one mask per sample, 'fresh': per load).\n\n"
        "exit codes: 0 done, 2 bad arguments/data, 3 non-finite loss, 130 Ctrl-C, 143 SIGTERM."
    )
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=epilog,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    g = p.add_argument_group("model and objective")
    g.add_argument("--model", choices=model_names(), default="raft_stereo")
    g.add_argument("--config", default=None, metavar="PRESET",
                   help="config preset of the model (default: the published architecture; 'tiny' for CPU demos)")
    g.add_argument("--objective", choices=tuple(engine.OBJECTIVES), default="ros_dcb", help="see below (default ros_dcb)")
    g.add_argument("--m", type=float, default=None, help="clip-range unit m (default 5 RAFT-Stereo, 2 IGEV-Stereo)")
    g.add_argument("--restore", default=None, metavar="CKPT",
                   help="initial weights: a published RAFT-Stereo/IGEV-Stereo/SR-Stereo checkpoint or ours")
    g = p.add_argument_group("data")
    g.add_argument("--dataset", choices=engine.DATASETS, default="synthetic",
                   help="training set (default: the procedural synthetic set, no download)")
    g.add_argument("--root", default=None, metavar="DIR", help="dataset folder (real datasets)")
    g.add_argument("--dape", default=None, metavar="PSEUDO_LABEL_DIR",
                   help="DAPE edge pseudo labels: fine-tune with the edge-aware loss")
    g.add_argument("--edge-weight", type=float, default=1.0, help="coefficient of the edge-aware loss (1)")
    g.add_argument("--edge-t", type=float, default=0.25,
                   help="edge-aware loss background threshold: pseudo edges <= t are supervised (0.25)")
    g.add_argument("--sparsify", choices=engine.SPARSIFY_MODES, default=None,
                   help="DAPE ground-truth sparsification (needs --dape)")
    g.add_argument("--crop", type=int, nargs=2, default=None, metavar=("H", "W"),
                   help="training crop (default 320 720 RAFT-Stereo, 320 736 IGEV-Stereo, 64 128 for 'tiny')")
    g.add_argument("--augment", choices=("on", "off"), default="on", help="upstream-style augmentation (on)")
    g.add_argument("--synthetic-samples", type=int, default=1000, help="length of the synthetic training set")
    g.add_argument("--val-samples", type=int, default=16, help="validation samples (held out)")
    g.add_argument("--num-workers", type=int, default=0,
                   help="DataLoader workers (0: in-process loading; items are deterministic either way)")
    g = p.add_argument_group("optimisation (upstream recipe: AdamW, OneCycleLR, clip 1.0, frozen BatchNorm)")
    g.add_argument("--steps", type=int, default=None,
                   help="optimisation steps (default 100000 RAFT-Stereo, 200000 IGEV-Stereo). With --resume, a "
                   "new total extends (or shortens) the run: OneCycleLR is re-planned for the new total and "
                   "fast-forwarded to the checkpoint's step, so the learning rate follows the new plan from "
                   "there (a line says so); the data stream continues as it would have")
    g.add_argument("--batch-size", type=int, default=None, help="global batch, split across ranks (default 6 / 8)")
    g.add_argument("--lr", type=float, default=2e-4, help="peak learning rate of OneCycleLR (2e-4)")
    g.add_argument("--warmup", type=float, default=0.01, metavar="FRACTION",
                   help="fraction of the schedule rising to the peak lr (OneCycleLR pct_start; upstream 0.01, "
                   "which is under 5 steps of a short CPU run)")
    g.add_argument("--weight-decay", type=float, default=1e-5)
    g.add_argument("--train-iters", type=int, default=None, help="updates per training forward (default 16 / 22)")
    g.add_argument("--valid-iters", type=int, default=32, help="updates at validation (32)")
    g.add_argument("--amp", choices=engine.AMP_MODES, default="off", help="autocast: off, fp16 (CUDA, GradScaler), bf16")
    g.add_argument("--skip-nonfinite", action="store_true",
                   help="skip steps with a non-finite loss instead of stopping")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    g = p.add_argument_group("output")
    g.add_argument("--out", default="runs/train", metavar="DIR", help="checkpoints, logs, TensorBoard (runs/train)")
    g.add_argument("--resume", action="store_true",
                   help="continue the run in --out with its saved settings (--out DIR --resume is enough); "
                   "flags given again must match, except logging, cadence, --steps, --num-workers, --device, "
                   "--valid-iters and --skip-nonfinite")
    g.add_argument("--overwrite", action="store_true", help="start afresh even if --out holds a checkpoint")
    g.add_argument("--log-every", type=int, default=100, metavar="K", help="metrics line every K steps (100)")
    g.add_argument("--val-every", type=int, default=1000, metavar="K",
                   help="validate at the start and every K steps (0: never)")
    g.add_argument("--ckpt-every", type=int, default=1000, metavar="K",
                   help="checkpoint every K steps (and at the end)")
    g.add_argument("--keep-checkpoints", action="store_true", help="also keep step_NNNNNN.pt copies")
    g.add_argument("--progress", choices=("auto", "bar", "plain"), default="auto",
                   help="tqdm bar (auto: when installed and stderr is a terminal) or plain lines")
    g.add_argument("--no-tensorboard", action="store_true", help="no TensorBoard scalars even if installed")
    return p


# --------------------------------------------------------------------------- setup
class Dist:
    """This process's place in the run (torchrun's environment variables)."""

    def __init__(self, device_arg: str, amp: str = "off") -> None:
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        cuda = engine.select_device(device_arg, amp=amp).type == "cuda"  # ValueError: fp16 on CPU
        self.device = torch.device(f"cuda:{self.local_rank}" if cuda else "cpu")
        if cuda:
            torch.cuda.set_device(self.device)
        self.main = self.rank == 0

    def init(self) -> None:
        if self.world > 1 and not dist.is_initialized():
            dist.init_process_group("nccl" if self.device.type == "cuda" else "gloo", init_method="env://")

    def close(self, clean: bool = True) -> None:
        if dist.is_initialized():
            if clean:
                # Let every rank finish its last collective before the gloo/nccl
                # threads are torn down (a rank leaving early aborted at exit).
                dist.barrier()
            dist.destroy_process_group()


class StopFlag:
    """SIGINT / SIGTERM set a flag checked between steps; a second signal aborts at once."""

    def __init__(self) -> None:
        self.signum: Optional[int] = None

    def install(self) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handle)

    def _handle(self, signum, _frame) -> None:
        if self.signum is not None:
            signal.signal(signal.SIGINT, signal.default_int_handler)
            raise KeyboardInterrupt
        self.signum = signum
        print(f"\n{signal.Signals(signum).name}: saving a checkpoint after this step (again to abort)",
              file=sys.stderr, flush=True)


class Reporter:
    """Rank 0's output: a tqdm bar or plain lines, log.jsonl and TensorBoard."""

    def __init__(self, args, out: Path, start: int, total: int, enabled: bool) -> None:
        self.enabled, self.total, self.start = enabled, total, start
        self.bar = self.writer = None
        self.jsonl = None
        self.window: Dict[str, List[float]] = {}
        self.t0 = time.perf_counter()
        if not enabled:
            return
        self.jsonl = engine.AppendLog(out / "log.jsonl")  # whole lines only, even on a full disk
        want_bar = args.progress == "bar" or (args.progress == "auto" and sys.stderr.isatty())
        if want_bar:
            try:
                from tqdm import tqdm

                self.bar = tqdm(total=total, initial=start, dynamic_ncols=True, desc="train", unit="step")
            except ImportError:
                self.bar = None
        if not args.no_tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.writer = SummaryWriter(log_dir=str(out / "tensorboard"))
            except ImportError:  # tensorboard not installed
                self.writer = None

    def line(self, text: str) -> None:
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.write(text)
        else:
            print(text, flush=True)

    def record(self, obj: Dict[str, Any]) -> None:
        if self.jsonl is not None:
            self.jsonl.write(obj)

    def scalars(self, prefix: str, values: Dict[str, float], step: int) -> None:
        if self.writer is not None:
            for k, v in values.items():
                if isinstance(v, (int, float)) and math.isfinite(v):
                    self.writer.add_scalar(f"{prefix}/{k}", v, step)

    def step(self, step: int, result: engine.StepResult, log_every: int) -> None:
        if not self.enabled:
            return
        for k, v in result.parts.items():
            self.window.setdefault(k, []).append(v)
        self.window.setdefault("skipped", []).append(float(result.skipped))
        done = step - self.start
        rate = (time.perf_counter() - self.t0) / max(done, 1)
        eta = rate * (self.total - step)
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix({k: f"{result.parts[k]:.3f}" for k in ("total", "init", "clip", "full", "edge")
                                  if k in result.parts}, refresh=False)
        if log_every and (step % log_every == 0 or step == self.total):
            mean = {k: float(np.mean(v)) for k, v in self.window.items()}
            self.window = {}
            parts = " ".join(f"{k} {mean[k]:.4f}" for k in ("init", "clip", "full", "edge") if k in mean)
            skipped = f" | skipped {int(round(mean['skipped'] * log_every))}" if mean.get("skipped") else ""
            self.line(f"step {step:>7d}/{self.total} | loss {mean['total']:.4f} ({parts}) | lr {result.lr:.2e} | "
                      f"{rate:.3f} s/step | ETA {_hms(eta)}{skipped}")
            self.record({"step": step, "lr": result.lr, **{f"loss/{k}": v for k, v in mean.items()}})
            self.scalars("train", {**{f"loss_{k}": v for k, v in mean.items()}, "lr": result.lr}, step)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        if self.writer is not None:
            self.writer.close()
        if self.jsonl is not None:
            self.jsonl.close()


def _hms(seconds: float) -> str:
    seconds = int(max(seconds, 0))
    return f"{seconds // 3600}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


def _fill_defaults(args, parser) -> None:
    spec = model_spec(args.model)
    up = spec.train_defaults  # upstream train_stereo.py defaults
    if args.config is None:
        args.config = spec.default_preset
    if args.config not in spec.presets:
        parser.error(f"--config must be one of {', '.join(spec.presets)} for {args.model}, got {args.config!r}")
    args.train_iters = up["train_iters"] if args.train_iters is None else args.train_iters
    args.batch_size = up["batch_size"] if args.batch_size is None else args.batch_size
    args.steps = up["steps"] if args.steps is None else args.steps
    if args.crop is None:
        args.crop = [64, 128] if args.config == "tiny" else list(up["crop"])
    args.m = spec.default_m if args.m is None else args.m
    for name in ("steps", "batch_size", "train_iters", "valid_iters"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    for name in ("log_every", "val_every", "ckpt_every", "num_workers"):
        if getattr(args, name) < 0:
            parser.error(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    if not (args.lr > 0 and math.isfinite(args.lr)):
        parser.error(f"--lr must be a positive number, got {args.lr}")
    if not 0.0 < args.warmup < 1.0:
        parser.error(f"--warmup must be a fraction in (0, 1), got {args.warmup}")
    if not (args.m > 0 and math.isfinite(args.m)):
        parser.error(f"--m must be a positive number, got {args.m}")
    if args.sparsify is not None and args.dape is None:
        parser.error("--sparsify needs --dape PSEUDO_LABEL_DIR (the edge maps it thins the ground truth with)")
    if args.dataset not in engine.SYNTHETIC and args.root is None:
        parser.error(f"--dataset {args.dataset} needs --root DIR")
    if args.synthetic_samples < 1 or args.val_samples < 0:
        parser.error("--synthetic-samples must be >= 1 and --val-samples >= 0")


def _datasets(args, multiple: int):
    """(training set, validation set or None)."""
    crop = tuple(args.crop)
    if crop[0] % multiple or crop[1] % multiple:
        raise ValueError(f"--crop {crop[0]} {crop[1]} must be multiples of {multiple} "
                         f"for {args.model} --config {args.config}")
    synthetic = args.dataset in engine.SYNTHETIC
    reader_edges = None if synthetic else args.dape
    train = engine.build_dataset(args.dataset, args.root, split="train", size=crop, num_samples=args.synthetic_samples,
                                 seed=args.seed, edge_root=reader_edges)
    if synthetic:  # saved with the run: real pairs are evaluated at this width (examples/evaluate.py --width auto)
        args.scene_width = float(train.scene_width)
    val = None
    if args.val_samples > 0:
        if synthetic:
            val = engine.build_dataset(args.dataset, split="val", size=crop, num_samples=args.val_samples,
                                       seed=args.seed)
        elif args.dataset == "sceneflow":
            val = engine.build_dataset("sceneflow", args.root, split="val")
        else:
            train, val = engine.holdout_split(train, args.val_samples)
    sparse = args.dataset in engine.SPARSE_DATASETS or args.sparsify == "fixed"
    augmentor = engine.build_augmentor(crop, sparse=sparse) if args.augment == "on" else None
    if augmentor is None and not synthetic:
        raise ValueError("--augment off needs a synthetic dataset (real images must be cropped to --crop)")
    train = engine.TrainingSet(train, augmentor=augmentor, seed=args.seed,
                               edge_root=args.dape if synthetic else None, sparsify=args.sparsify)
    return train, val


def parse_args(argv: Optional[List[str]] = None):
    """``(parser, args, given)``: the parsed arguments and the names of those
    given on the command line (rather than left at their defaults)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    # parsed again into a namespace that already holds every name, so argparse
    # fills in no default: what is still _UNSET was not on the command line
    marked = parser.parse_args(argv, namespace=argparse.Namespace(**dict.fromkeys(vars(args), _UNSET)))
    return parser, args, {name for name, value in vars(marked).items() if value is not _UNSET}


def _fits(action: argparse.Action, value: Any) -> bool:
    """Whether ``value`` (from a saved config) is something the flag of ``action`` could have parsed."""
    if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction)):
        return isinstance(value, bool)
    if value is None:
        return action.default is None
    if action.nargs not in (None, "?"):
        return isinstance(value, list) and len(value) > 0 and all(_fits_one(action, v) for v in value)
    return _fits_one(action, value)


def _fits_one(action: argparse.Action, value: Any) -> bool:
    kind = action.type or str
    if isinstance(value, bool) or (kind is float and not isinstance(value, (int, float))) \
            or (kind is int and not isinstance(value, int)) or (kind is str and not isinstance(value, str)):
        return False
    if kind is float and not math.isfinite(value):
        return False
    return action.choices is None or value in action.choices


def _resume_settings(args, given: Set[str], saved: Dict[str, Any],
                     parser: Optional[argparse.ArgumentParser] = None) -> None:
    """Take the run's settings from a checkpoint's saved config into ``args``
    (before :func:`_fill_defaults`). A field given on the command line keeps its
    new value if it is in ``RESUME_MAY_CHANGE`` and must equal the saved one
    otherwise; fields the checkpoint lacks keep their current value. With
    ``parser``, every saved value taken must be one its flag could have parsed.

    Raises:
        ValueError: naming every field whose new value would make it another run,
            or a saved value no flag could have given (a damaged config).
    """
    if not isinstance(saved, dict):
        raise ValueError(f"its saved config is not a dict of settings (got {type(saved).__name__})")
    saved = {**RESUME_DEFAULTS, **saved}
    actions = {a.dest: a for a in parser._actions} if parser is not None else {}
    refused = []
    for name, value in saved.items():
        if name in RESUME_IGNORED or not hasattr(args, name):
            continue
        if name not in given:
            if name in actions and not _fits(actions[name], value):
                raise ValueError(f"its saved setting {name} = {value!r} is not a valid "
                                 f"{actions[name].option_strings[0] if actions[name].option_strings else name}: "
                                 "the run's config is damaged; start a new run in another --out")
            setattr(args, name, value)
        elif name not in RESUME_MAY_CHANGE and _plain(getattr(args, name)) != _plain(value):
            refused.append(f"{name}: checkpoint {value!r}, now {getattr(args, name)!r}")
    if refused:
        raise ValueError("cannot resume: these settings differ from the checkpoint's and would make it a different "
                         "run: " + "; ".join(refused) + ". Leave them out to continue the run as it was "
                         "(python examples/train.py --out DIR --resume), or start a new run in another --out")


def _plain(value: Any) -> Any:
    """A value as a checkpoint's config stores it (tuples as lists, paths as strings)."""
    return list(value) if isinstance(value, tuple) else str(value) if isinstance(value, Path) else value


def _fast_forward(scheduler, step: int) -> None:
    """Put a freshly built scheduler at ``step`` of its own plan, setting the
    optimizer's learning rate to the plan's value there."""
    scheduler.last_epoch = step - 1
    with warnings.catch_warnings():  # "lr_scheduler.step() before optimizer.step()": intended here
        warnings.simplefilter("ignore", UserWarning)
        scheduler.step()


def main(argv: Optional[List[str]] = None) -> int:
    return engine.run_program(lambda: _main(argv))


def _read_resume_source(args, given: Set[str], parser, out: Path, ckpt_path: Path) -> Optional[Dict[str, Any]]:
    """With ``--resume``: the checkpoint to continue (None when the run has not saved
    one yet), its settings merged into ``args``; refuses a folder that holds no run."""
    config_path = out / CONFIG
    resume, source = None, ckpt_path
    try:
        if ckpt_path.exists():
            resume = engine.load_training_checkpoint(ckpt_path)
            saved = resume.get("config", {})
        elif config_path.exists():
            source = config_path
            try:
                saved = json.loads(config_path.read_text(encoding="utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError) as err:
                raise ValueError(f"it is not a JSON file of settings ({err})") from None
        else:
            raise engine.UserError(f"--resume: {out} holds no {CHECKPOINT} and no {CONFIG}, so there is no run to "
                                   "continue: start it without --resume (or check --out)")
        _resume_settings(args, given, saved, parser)
    except (FileNotFoundError, ValueError) as err:
        raise engine.UserError(f"--resume {source}: {err}") from None
    return resume


def _main(argv: Optional[List[str]]) -> int:
    parser, args, given = parse_args(argv)
    if args.resume and args.overwrite:
        parser.error("--resume and --overwrite exclude each other")
    out = Path(args.out)
    ckpt_path = out / CHECKPOINT
    # rank 0 holds --out for the whole run: a second run on the same folder is refused
    held = engine.OutputFolder(out) if int(os.environ.get("RANK", "0")) == 0 else None
    try:
        resume = _read_resume_source(args, given, parser, out, ckpt_path) if args.resume else None
        if args.resume and resume is None:
            print(f"--resume: {out} holds no checkpoint yet: starting the run from step 0 with its saved "
                  f"settings ({out / CONFIG})", flush=True)
        _fill_defaults(args, parser)
        try:
            rank = Dist(args.device, args.amp)
            if args.batch_size % rank.world:
                parser.error(f"--batch-size {args.batch_size} must be divisible by the number of processes "
                             f"({rank.world})")
        except ValueError as err:
            parser.error(str(err))
        if ckpt_path.exists() and not (args.resume or args.overwrite):
            raise engine.UserError(f"{ckpt_path} exists: pass --resume to continue it or --overwrite to start afresh")
        rank.init()
        clean = False
        try:
            code = _run(args, rank, out, ckpt_path, resume)
            clean = True  # every rank returns from _run together (stop flags are all-reduced)
            return code
        finally:
            rank.close(clean)
    finally:
        if held is not None:
            held.release()


def _run(args, rank: Dist, out: Path, ckpt_path: Path, resume: Optional[Dict[str, Any]]) -> int:
    engine.seed_everything(args.seed)
    say = (lambda text: print(text, flush=True)) if rank.main else (lambda text: None)

    # ---- model, objective, data (bad paths and arguments: exit 2)
    try:
        model, objective = engine.prepare_model(args.model, args.config, args.objective, args.m)
        config = objective.config
        if args.dape is not None:
            config = dataclasses.replace(config, low_res=False)
        if args.restore and resume is None:  # resuming: the weights come from the checkpoint
            engine.restore_weights(model, args.restore)
        train_set, val_set = _datasets(args, spec_for(model).multiple(model))
        train_set[(0, 0)]  # one item read here, before any work: a missing package or unreadable data says so now
        sampler = engine.StepBatchSampler(len(train_set), args.batch_size, seed=args.seed, num_steps=args.steps,
                                     rank=rank.rank, world_size=rank.world)
    except (FileNotFoundError, ValueError, ImportError) as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_USAGE

    model.to(rank.device)
    module = engine.TrainingModule(model, config=config).to(rank.device)
    optimizer, scheduler = engine.build_optimizer(module.parameters(), args.lr, args.steps, weight_decay=args.weight_decay,
                                                   warmup=args.warmup)
    scaler = engine.make_scaler(rank.device, args.amp)
    start = 0
    if resume is not None:
        planned = int(resume.get("config", {}).get("steps", args.steps))
        replan = planned != args.steps and int(resume["step"]) < args.steps
        if replan:  # --steps changed: keep the scheduler just built for the new total, not the saved one
            resume = {**resume, "scheduler": scheduler.state_dict()}
        try:
            start = engine.restore_training_state(resume, model=model, optimizer=optimizer, scheduler=scheduler,
                                                  scaler=scaler)
        except ValueError as err:
            raise engine.UserError(f"--resume {ckpt_path}: {err}") from None
        if replan:
            old_lr = optimizer.param_groups[0]["lr"]
            _fast_forward(scheduler, start)
            say(f"--steps {planned} -> {args.steps}: OneCycleLR re-planned for {args.steps} steps and fast-forwarded "
                f"to step {start}: lr {old_lr:.3e} -> {optimizer.param_groups[0]['lr']:.3e}")
        del resume
    model.train()
    engine.freeze_bn(model)
    sampler.start_step = start
    net = module
    if rank.world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        net = DDP(module, device_ids=[rank.device.index] if rank.device.type == "cuda" else None,
                  find_unused_parameters=True)
    if rank.main:
        engine.write_json(out / CONFIG, engine.config_dict(args))
    nparams = sum(p.numel() for p in model.parameters())
    say(f"{args.model} ({args.config}, {nparams / 1e6:.2f} M parameters{', SRU attached' if objective.sru else ''}), "
        f"objective {args.objective}: {config}")
    say(f"data: {args.dataset} ({len(train_set)} samples{', DAPE edges ' + args.dape if args.dape else ''}"
        f"{', sparsify ' + args.sparsify if args.sparsify else ''}), batch {args.batch_size}"
        f"{f' ({args.batch_size // rank.world} x {rank.world} ranks)' if rank.world > 1 else ''}, "
        f"crop {args.crop[0]}x{args.crop[1]}, device {rank.device}, amp {args.amp}")
    if start:
        say(f"resumed from {ckpt_path} at step {start}")
    if start >= args.steps:
        say(f"nothing to do: the checkpoint is at step {start} of {args.steps}")
        return 0

    def save(step: int) -> None:
        if not rank.main:
            return
        state = engine.training_state(model=model, optimizer=optimizer, scheduler=scheduler, scaler=scaler, step=step,
                                 data={**sampler.state_dict(), "step": step}, config=engine.config_dict(args))
        engine.save_checkpoint(ckpt_path, **state)
        if args.keep_checkpoints:
            engine.save_checkpoint(out / f"step_{step:06d}.pt", **state)

    def validate(step: int) -> None:
        if not rank.main or val_set is None:
            return
        res = engine.evaluate(model, val_set, iters=args.valid_iters, device=rank.device, amp=args.amp,
                       max_samples=args.val_samples)
        m = res.metrics
        report.line(f"val    {step:>7d} | EPE {m['px/epe']:.3f} | >1px {m['px/bad1']:.2f}% | "
                    f">2px {m['px/bad2']:.2f}% | >3px {m['px/bad3']:.2f}% | {res.num_samples} samples")
        report.record({"step": step, "val": {k: m[k] for k in ("px/epe", "px/bad1", "px/bad2", "px/bad3", "px/d1")}})
        report.scalars("val", {"epe": m["px/epe"], "bad1": m["px/bad1"], "bad2": m["px/bad2"],
                               "bad3": m["px/bad3"]}, step)

    stop = StopFlag()
    stop.install()
    report = Reporter(args, out, start, args.steps, rank.main)
    step = saved_at = validated_at = start

    def after_step(done: int, result: engine.StepResult) -> None:
        nonlocal step, saved_at, validated_at
        step = done
        report.step(step, result, args.log_every)
        if args.ckpt_every and step % args.ckpt_every == 0:
            save(step)
            saved_at = step
        if args.val_every and step % args.val_every == 0:
            validate(step)
            validated_at = step

    if args.val_every and start == 0:
        validate(0)  # the starting point, for comparison
    try:
        engine.fit(module, train_set, config=config, steps=args.steps, batch_size=args.batch_size, iters=args.train_iters,
              optimizer=optimizer, scheduler=scheduler, scaler=scaler, device=rank.device, amp=args.amp,
              sampler=sampler, num_workers=args.num_workers, net=net, edge_weight=args.edge_weight,
              edge_t=args.edge_t, skip_nonfinite=args.skip_nonfinite, hooks=[after_step],
              stop=lambda: stop.signum is not None)
    except engine.NonFiniteLossError as err:
        report.close()
        kept = (f"the last good checkpoint is {ckpt_path} (step {saved_at})" if ckpt_path.exists()
                else "no checkpoint was written")
        print(f"error: {err} at step {step + 1}; stopped without saving: {kept}. Lower --lr, check the data, "
              f"or pass --skip-nonfinite to skip such steps.", file=sys.stderr, flush=True)
        return EXIT_NONFINITE
    if saved_at != step:
        save(step)
    if stop.signum is not None and step < args.steps:
        report.close()
        say(f"interrupted at step {step}: checkpoint {ckpt_path}; continue with --resume")
        return EXIT_SIGINT if stop.signum == signal.SIGINT else EXIT_SIGTERM
    if args.val_every and validated_at != step:
        validate(step)
    report.close()
    if rank.world > 1:
        digests: List[Optional[str]] = [None] * rank.world
        dist.all_gather_object(digests, engine.parameter_digest(model))
        if len(set(digests)) != 1:
            print(f"error: parameters differ between ranks: {digests}", file=sys.stderr)
            return 1
        say(f"parameters identical on all {rank.world} ranks (sha256 {digests[0][:16]})")
    weights = out / WEIGHTS
    if rank.main:  # the finished model alone, as upstream's final .pth: for predict, evaluate, pseudo labels
        engine.save_checkpoint(weights, model=model.state_dict(), config=engine.config_dict(args), step=step)
    elapsed = time.perf_counter() - report.t0
    say(f"done: {step - start} steps in {elapsed:.1f} s; checkpoint {ckpt_path}, weights {weights}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
