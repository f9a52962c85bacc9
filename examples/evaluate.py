"""Evaluate a checkpoint (stepreg's or a published one) on stereo datasets.

    python examples/evaluate.py --checkpoint runs/demo/checkpoint.pt \\
        --dataset synthetic_target motorcycle --out runs/demo/eval

Prints a metrics table (EPE, bad-1/2/3 %, D1 %, EPE on edge / flat regions;
pixel-weighted over the dataset), writes every metric of every dataset to
``OUT/metrics.json`` and colourised disparity, ground-truth, error and edge
PNGs of the first ``--save-images`` samples to ``OUT/<dataset>/``.

A stepreg checkpoint knows its model, preset, objective and m; for published
checkpoints pass ``--model`` / ``--config`` (and ``--objective sru`` or
``reference`` for SR-Stereo weights; SRU weights are also detected by name).
Exit codes: 0 done, 2 bad arguments, checkpoint or data.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import List, Optional

from stepreg import training as T
from stepreg.evaluation import evaluate, format_table, load_model

DATASETS = ("synthetic", "synthetic_target", "motorcycle", "sceneflow", "kitti2012", "kitti2015", "middlebury", "eth3d")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default=None, metavar="CKPT", help="weights (omit: random weights, a smoke test)")
    p.add_argument("--model", choices=T.MODELS, default=None, help="default: from the checkpoint, else raft_stereo")
    p.add_argument("--config", default=None, metavar="PRESET",
                   help="config preset (default: from the checkpoint / published)")
    p.add_argument("--objective", choices=tuple(T.OBJECTIVES), default=None,
                   help="only whether an SRU is attached matters here (default: from the checkpoint)")
    p.add_argument("--m", type=float, default=None, help="SRU clip-range unit (default: from the checkpoint / 5 / 2)")
    p.add_argument("--dataset", nargs="+", choices=DATASETS, default=["synthetic_target"], metavar="NAME",
                   help=f"one or more of {', '.join(DATASETS)} (default synthetic_target)")
    p.add_argument("--root", default=None, metavar="DIR", help="folder of the real dataset(s)")
    p.add_argument("--num-samples", type=int, default=None,
                   help="samples per dataset (synthetic: how many to draw, default 32; real: the first N, default all)")
    p.add_argument("--size", type=int, nargs=2, default=None, metavar=("H", "W"),
                   help="synthetic image size (default: the checkpoint's training crop, else 64 128)")
    p.add_argument("--seed", type=int, default=None,
                   help="synthetic scene seed (default: the training seed; held-out scenes)")
    p.add_argument("--valid-iters", type=int, default=32, help="updates per forward (32)")
    p.add_argument("--amp", choices=T.AMP_MODES, default="off")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--out", default="runs/eval", metavar="DIR", help="metrics.json and PNGs (runs/eval)")
    p.add_argument("--save-images", type=int, default=4, metavar="K",
                   help="PNGs for the first K samples per dataset (4)")
    return p


def _dataset(name: str, args, saved: dict):
    if name == "motorcycle":
        from stepreg.data import motorcycle

        return [motorcycle()]
    if name in ("synthetic", "synthetic_target"):
        size = args.size or saved.get("crop") or [64, 128]
        seed = args.seed if args.seed is not None else int(saved.get("seed", 0))
        return T.build_dataset(name, split="val", size=size, num_samples=args.num_samples or 32, seed=seed)
    if args.root is None:
        raise ValueError(f"dataset {name} needs --root DIR")
    return T.build_dataset(name, args.root, split="val" if name == "sceneflow" else "train")


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.valid_iters < 1 or (args.num_samples is not None and args.num_samples < 1) or args.save_images < 0:
        parser.error("--valid-iters and --num-samples must be >= 1, --save-images >= 0")
    if args.model is not None and args.config is not None and args.config not in T.config_presets(args.model):
        parser.error(f"--config must be one of {', '.join(T.config_presets(args.model))} for {args.model}")
    try:
        device = T.select_device(args.device, amp=args.amp)
    except ValueError as err:
        parser.error(str(err))
    try:
        loaded = load_model(args.checkpoint, model=args.model, preset=args.config, objective=args.objective,
                            m=args.m, device=device)
        sets = {name: _dataset(name, args, loaded.saved_config) for name in args.dataset}
    except (FileNotFoundError, ValueError, ImportError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.checkpoint is None:
        print("warning: no --checkpoint: evaluating random weights", file=sys.stderr)
    extras = (f", SRU m={loaded.m:g}" if loaded.sru else "") + (", DAPE edge estimator" if loaded.estimator else "")
    print(f"model: {loaded.name} ({loaded.preset}{extras}) from {loaded.checkpoint or 'random init'}; "
          f"{args.valid_iters} iterations, device {device}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results, report = {}, {}
    for name, ds in sets.items():
        t0 = time.perf_counter()
        n = len(ds) if args.num_samples is None else min(len(ds), args.num_samples)

        def progress(done: int, total: int, name=name) -> None:
            if done == total or done % 10 == 0:
                print(f"  {name}: {done}/{total}", flush=True)

        try:
            res = evaluate(loaded.model, ds, iters=args.valid_iters, device=device, amp=args.amp, max_samples=n,
                           vis_dir=out / name, num_vis=args.save_images, estimator=loaded.estimator,
                           progress=progress)
        except (FileNotFoundError, ValueError, ImportError) as err:
            print(f"error: {name}: {err}", file=sys.stderr)
            return 2
        results[name] = res.metrics
        report[name] = {"num_samples": res.num_samples, "seconds_per_sample": res.seconds,
                        "wall_seconds": time.perf_counter() - t0, "images": [str(p) for p in res.images],
                        "metrics": res.metrics}
    summary = {"checkpoint": loaded.checkpoint, "model": loaded.name, "config": loaded.preset, "sru": loaded.sru,
               "m": loaded.m, "valid_iters": args.valid_iters, "datasets": report}
    (out / "metrics.json").write_text(json.dumps(summary, indent=2) + "\n")
    print()
    print(format_table(results))
    print()
    print("(EPE in px; >Npx = % of pixels off by more than N px; D1 = KITTI's >3px and >5%; "
          "edge / flat = pixels on / off ground-truth disparity edges; pixel-weighted)")
    print(f"metrics: {out / 'metrics.json'}")
    for name in sets:
        if report[name]["images"]:
            print(f"images:  {out / name}/ ({len(report[name]['images'])} PNGs: *_disp, *_gt, *_error, *_edge, *_left)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
