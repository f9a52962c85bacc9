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
import os
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional

from stepreg import engine
from stepreg.adapters import model_names, model_spec
from stepreg.cli import common
from stepreg.engine.data import DATASETS, SPARSIFY_MODES, SYNTHETIC
from stepreg.engine.objectives import OBJECTIVES
from stepreg.engine.recipe import AMP_MODES

# --resume takes every setting from the run's saved config; given again, a flag must equal the saved
# value unless it leaves the run the same (may_change; --steps extends or shortens it).
RESUME = engine.run.ResumeRules(
    may_change=("steps", "num_workers", "device", "valid_iters", "skip_nonfinite", "skip_unreadable", "log_every",
                "val_every", "ckpt_every", "keep_checkpoints", "progress", "no_tensorboard"),
    ignored=("out", "resume", "overwrite"), defaults={"edge_t": 0.25, "warmup": 0.01},
    command="python examples/train.py --out DIR --resume")


def build_parser() -> argparse.ArgumentParser:
    objectives = "\n".join(f"  {name:<10} {text}" for name, text in OBJECTIVES.items())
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
    g.add_argument("--objective", choices=tuple(OBJECTIVES), default="ros_dcb", help="see below (default ros_dcb)")
    g.add_argument("--m", type=float, default=None, help="clip-range unit m (default 5 RAFT-Stereo, 2 IGEV-Stereo)")
    g.add_argument("--restore", default=None, metavar="CKPT",
                   help="initial weights: a published RAFT-Stereo/IGEV-Stereo/SR-Stereo checkpoint or ours")
    g = p.add_argument_group("data")
    g.add_argument("--dataset", choices=DATASETS, default="synthetic",
                   help="training set (default: the procedural synthetic set, no download)")
    g.add_argument("--root", default=None, metavar="DIR", help="dataset folder (real datasets)")
    g.add_argument("--dape", default=None, metavar="PSEUDO_LABEL_DIR",
                   help="DAPE edge pseudo labels: fine-tune with the edge-aware loss")
    g.add_argument("--edge-weight", type=float, default=1.0, help="coefficient of the edge-aware loss (1)")
    g.add_argument("--edge-t", type=float, default=0.25,
                   help="edge-aware loss background threshold: pseudo edges <= t are supervised (0.25)")
    g.add_argument("--sparsify", choices=SPARSIFY_MODES, default=None,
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
    g.add_argument("--amp", choices=AMP_MODES, default="off", help="autocast: off, fp16 (CUDA, GradScaler), bf16")
    g.add_argument("--skip-nonfinite", action="store_true",
                   help="skip steps with a non-finite loss instead of stopping")
    g.add_argument("--skip-unreadable", action="store_true",
                   help="train on past training images that cannot be read (each replaced by the next readable "
                   "item, named in the log and counted at the end) instead of stopping")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    g = p.add_argument_group("output")
    g.add_argument("--out", default="runs/train", metavar="DIR", help="checkpoints, logs, TensorBoard (runs/train)")
    g.add_argument("--resume", action="store_true",
                   help="continue the run in --out with its saved settings (--out DIR --resume is enough); "
                   "flags given again must match, except logging, cadence, --steps, --num-workers, --device, "
                   "--valid-iters, --skip-nonfinite and --skip-unreadable")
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


def _fill_defaults(args, parser) -> None:
    spec = model_spec(args.model)
    args.config = spec.default_preset if args.config is None else args.config
    if args.config not in spec.presets:
        parser.error(f"--config must be one of {', '.join(spec.presets)} for {args.model}, got {args.config!r}")
    for name in ("train_iters", "batch_size", "steps"):  # upstream train_stereo.py defaults
        setattr(args, name, spec.train_defaults[name] if getattr(args, name) is None else getattr(args, name))
    if args.crop is None:
        args.crop = [64, 128] if args.config == "tiny" else list(spec.train_defaults["crop"])
    args.m = spec.default_m if args.m is None else args.m
    common.require(parser, args, ge1=("steps", "batch_size", "train_iters", "valid_iters", "synthetic_samples"),
                   ge0=("log_every", "val_every", "ckpt_every", "num_workers", "val_samples"), positive=("lr", "m"),
                   fraction=("warmup",))
    if args.sparsify is not None and args.dape is None:
        parser.error("--sparsify needs --dape PSEUDO_LABEL_DIR (the edge maps it thins the ground truth with)")
    if args.dataset not in SYNTHETIC and args.root is None:
        parser.error(f"--dataset {args.dataset} needs --root DIR")


def _datasets(args, multiple: int):
    """(training set, validation set or None); the scene width of a synthetic set goes into ``args``."""
    if args.crop[0] % multiple or args.crop[1] % multiple or min(args.crop) < multiple:
        raise ValueError(f"--crop {args.crop[0]} {args.crop[1]} must be positive multiples of {multiple} "
                         f"for {args.model} --config {args.config}")
    if args.augment == "off" and args.dataset not in SYNTHETIC:
        raise ValueError("--augment off needs a synthetic dataset (real images must be cropped to --crop)")
    train, val = engine.data.training_sets(args.dataset, args.root, crop=args.crop, seed=args.seed,
                                      num_samples=args.synthetic_samples, val_samples=args.val_samples,
                                      augment=args.augment == "on", edge_root=args.dape, sparsify=args.sparsify,
                                      skip_unreadable=args.skip_unreadable)
    if args.dataset in SYNTHETIC:  # saved with the run: real pairs are seen at this width (--width auto)
        args.scene_width = float(train.base.scene_width)
    return train, val


def main(argv: Optional[List[str]] = None) -> int:
    return engine.outputs.run_program(lambda: _main(argv))


def _main(argv: Optional[List[str]]) -> int:
    parser = build_parser()
    args, given = RESUME.parse_args(parser, argv)
    if args.resume and args.overwrite:
        parser.error("--resume and --overwrite exclude each other")
    out = Path(args.out)
    ckpt_path = out / engine.run.RunOptions.CHECKPOINT
    # rank 0 holds --out for the whole run: a second run on the same folder is refused
    held = engine.outputs.OutputFolder(out, inputs={"--root": args.root}) if int(os.environ.get("RANK", "0")) == 0 else None
    try:
        resume = RESUME.read(out, args, given, parser) if args.resume else None
        if args.resume and resume is None:
            print(f"--resume: {out} holds no checkpoint yet: starting the run from step 0 with its saved "
                  f"settings ({out / engine.run.RunOptions.CONFIG})", flush=True)
        _fill_defaults(args, parser)
        try:
            procs = engine.run.Processes(args.device, args.amp)  # ValueError: fp16 on CPU, no CUDA
            if args.batch_size % procs.world:
                parser.error(f"--batch-size {args.batch_size} must be divisible by the number of processes "
                             f"({procs.world})")
        except ValueError as err:
            parser.error(str(err))
        if ckpt_path.exists() and not (args.resume or args.overwrite):
            raise engine.outputs.UserError(f"{ckpt_path} exists: pass --resume to continue it or --overwrite to start afresh")
        procs.start()
        clean = False
        try:
            code = _run(args, procs, out, resume)
            clean = True  # every rank returns from _run together (stop flags are all-reduced)
            return code
        finally:
            procs.close(clean)
    finally:
        if held is not None:
            held.release()


def _run(args, procs: engine.run.Processes, out: Path, resume: Optional[Dict[str, Any]]) -> int:
    engine.state.seed_everything(args.seed)
    try:  # model, objective, data: bad paths and arguments exit 2
        model, objective = engine.models.prepare_model(args.model, args.config, args.objective, args.m)
        config = dataclasses.replace(objective.config, low_res=False) if args.dape is not None else objective.config
        if args.restore and resume is None:  # resuming: the weights come from the checkpoint
            engine.models.restore_weights(model, args.restore)
        train_set, val_set = _datasets(args, model_spec(args.model).multiple(model))
        first = train_set[(0, 0)]  # one item read here, before any work: a missing package or unreadable data says so now
        if "left" not in first:
            raise engine.data.UnreadableSample(f"{first['unreadable'][0]}: replace the file, or pass --skip-unreadable")
        cfg = engine.TrainConfig(config, args.steps, args.batch_size, args.train_iters, lr=args.lr,
                                 weight_decay=args.weight_decay, warmup=args.warmup, amp=args.amp,
                                 skip_nonfinite=args.skip_nonfinite, edge_weight=args.edge_weight,
                                 edge_t=args.edge_t, seed=args.seed, num_workers=args.num_workers)
        module = engine.TrainingModule(model.to(procs.device), config=config).to(procs.device)
        options = engine.run.RunOptions(out, log_every=args.log_every, val_every=args.val_every,
                                    ckpt_every=args.ckpt_every, keep_checkpoints=args.keep_checkpoints,
                                    progress=args.progress, tensorboard=not args.no_tensorboard,
                                    valid_iters=args.valid_iters, val_samples=args.val_samples)
        run = engine.run.TrainingRun(module, train_set, cfg, options, settings=engine.state.config_dict(args),
                                 processes=procs, val_set=val_set)
    except (FileNotFoundError, ValueError, ImportError) as err:
        raise engine.outputs.UserError(str(err)) from None
    if resume is not None:
        try:
            run.restore(resume)
        except ValueError as err:
            raise engine.outputs.UserError(f"--resume {run.checkpoint_path}: {err}") from None
        del resume
    run.prepare()  # train mode, frozen BatchNorm, config.json
    nparams, sru = sum(p.numel() for p in model.parameters()), ", SRU attached" if objective.sru else ""
    procs.say(f"{args.model} ({args.config}, {nparams / 1e6:.2f} M parameters{sru}), objective {args.objective}: {config}")
    held = f", {len(val_set)} held out (--val-samples)" if val_set and args.dataset in engine.data.SPARSE_DATASETS else ""
    procs.say(f"data: {args.dataset} ({len(train_set)} samples{held}{', DAPE edges ' + args.dape if args.dape else ''}"
              f"{', sparsify ' + args.sparsify if args.sparsify else ''}), batch {args.batch_size}"
              f"{f' ({args.batch_size // procs.world} x {procs.world} ranks)' if procs.world > 1 else ''}, "
              f"crop {args.crop[0]}x{args.crop[1]}, device {procs.device}, amp {args.amp}")
    return run.run()


if __name__ == "__main__":
    sys.exit(main())
