"""The whole DAPE pipeline on the procedural source / target domains, in one program.

    python examples/dape.py                      # tiny RAFT-Stereo, ~15 minutes on a 2-core CPU
    python examples/dape.py --model igev_stereo --pretrain-steps 2000 --finetune-steps 1000

1. **Pre-train** the stereo model on the synthetic *source* domain (dense
   ground truth, the demo's recipe), then DAPE's EdgeEstimator **separately, on
   the frozen model** (``--estimator-steps`` on source scenes the model never
   saw; it reads IGEV-Stereo's init disparity, or RAFT-Stereo's detached final
   prediction). ``--estimator-loss balanced`` (default): class-weighted BCE
   (``--estimator-share``); ``authors``: their SmoothL1 (the reference; at this
   scale its outputs rarely reach the pseudo-label threshold). ``--restore CKPT``
   starts from a checkpoint instead (its estimator too, if it has one; otherwise
   only the estimator is trained).
2. **Pseudo labels**: the pre-trained pair writes an edge PNG per image of the
   synthetic *target* domain (``stepreg.engine.pseudo_labels.label_dataset``), scored against
   the target's ground-truth edges (precision / recall of edge >= 0.25).
3. **Fine-tune** on the target's *sparse* ground truth (``stepreg.dape.sparsify``:
   edge pixels dropped, half the rest kept; the same masks for both arms), twice
   from the same weights and data order: without and with the edge-aware loss
   (``stepreg.dape.edge_aware_loss`` on init + predictions); the low-resolution
   clip term off in both, as the authors fine-tune.
4. **Evaluate** the three models on held-out target scenes with dense ground
   truth (all, edge and flat pixels): a table and ``OUT/results.json``.

Outputs under ``--out`` (default ``runs/dape``): ``pretrained.pt``,
``finetuned_sparse.pt``, ``finetuned_dape.pt`` (for evaluate.py and predict.py),
``pseudo_labels/``, ``results.json``, PNGs per model under ``images/``.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import functools
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional

from stepreg import engine
from stepreg.adapters import model_names, model_spec
from stepreg.cli import common
from stepreg.dape import EdgeEstimator
from stepreg.engine.config import ESTIMATOR_LOSSES
from stepreg.engine.data import SPARSIFY_MODES
from stepreg.engine.objectives import OBJECTIVES
from stepreg.engine.recipe import AMP_MODES

ESTIMATOR_SEED = 1000  # generator seed offset of the estimator's source scenes

COLUMNS = (("EPE", "px/epe"), ("EPE edge", "px/edge/epe"), ("EPE flat", "px/flat/epe"),
           (">3px%", "px/bad3"), (">3px% edge", "px/edge/bad3"), (">3px% flat", "px/flat/bad3"))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 2)[2],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", choices=model_names(), default="raft_stereo")
    p.add_argument("--config", default="tiny", metavar="PRESET", help="config preset (tiny)")
    p.add_argument("--objective", choices=tuple(OBJECTIVES), default="ros_dcb",
                   help="pre-training objective (ros_dcb)")
    p.add_argument("--m", type=float, default=None)
    p.add_argument("--restore", default=None, metavar="CKPT", help="skip pre-training: start from this checkpoint")
    p.add_argument("--pretrain-steps", type=int, default=360, help="stereo pre-training steps (360, as the demo)")
    p.add_argument("--estimator-steps", type=int, default=600,
                   help="edge-estimator steps on the frozen pre-trained model (600)")
    p.add_argument("--estimator-loss", choices=tuple(ESTIMATOR_LOSSES), default="balanced",
                   help="balanced: class-weighted BCE (default); authors: their SmoothL1 (the reference)")
    p.add_argument("--estimator-share", type=float, default=None, metavar="S",
                   help="--estimator-loss balanced: weight share of the edge pixels, in (0, 1) "
                        "(default: edge_estimator_bce_loss's)")
    p.add_argument("--estimator-batch", type=int, default=8)
    p.add_argument("--finetune-steps", type=int, default=200)
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--lr", type=float, default=2e-3, help="pre-training (and estimator) peak learning rate")
    p.add_argument("--warmup", type=float, default=0.25, metavar="FRACTION",
                   help="pre-training's warm-up: the fraction of its schedule rising to --lr (0.25, as the demo)")
    p.add_argument("--finetune-lr", type=float, default=2e-4)
    p.add_argument("--crop", type=int, nargs=2, default=(64, 128), metavar=("H", "W"), help="image size (64 128)")
    p.add_argument("--train-iters", type=int, default=8)
    p.add_argument("--valid-iters", type=int, default=16)
    p.add_argument("--source-samples", type=int, default=100_000,
                   help="synthetic source scenes for pre-training (fresh scenes: none repeats)")
    p.add_argument("--target-samples", type=int, default=64, help="target scenes to label and fine-tune on")
    p.add_argument("--eval-samples", type=int, default=32, help="held-out target scenes to evaluate on")
    p.add_argument("--edge-weight", type=float, default=1.0, help="coefficient of the edge-aware loss")
    p.add_argument("--edge-t", type=float, default=0.25,
                   help="edge-aware loss background threshold: pseudo edges <= t are supervised (0.25)")
    p.add_argument("--sparsify", choices=SPARSIFY_MODES, default="fixed", help="fixed (default) or fresh masks")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--amp", choices=AMP_MODES, default="off")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--save-images", type=int, default=2, metavar="K", help="PNGs of the first K evaluation scenes")
    p.add_argument("--out", default="runs/dape", metavar="DIR")
    return p


def _train(module, dataset, phase, steps: int, *, label: str, device, params=None, **cfg) -> List[float]:
    """``steps`` steps of :func:`stepreg.engine.fit` with the :class:`~stepreg.engine.TrainConfig`
    ``phase(steps=steps, **cfg)``, a progress line every fifth of them; the per-step total losses."""
    if steps < 1:
        return []
    losses: List[float] = []
    progress = engine.progress.Progress(steps, every=max(1, steps // 5), label=label)
    engine.fit(module, dataset, phase(steps=steps, **cfg), device=device, params=params,
               hooks=[progress, lambda step, result: losses.append(result.parts["total"])])
    return losses


def _save(path: Path, model, estimator, args, step: int) -> None:
    extra = {} if estimator is None else {"edge_estimator": estimator.state_dict()}
    engine.state.save_checkpoint(path, model=model.state_dict(), step=step, config=engine.state.config_dict(args), **extra)


def main(argv: Optional[List[str]] = None) -> int:
    return engine.outputs.run_program(lambda: _main(argv))


def _main(argv: Optional[List[str]]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    spec = model_spec(args.model)
    if args.config not in spec.presets:
        parser.error(f"--config must be one of {', '.join(spec.presets)} for {args.model}")
    common.require(parser, args, ge0=("pretrain_steps", "estimator_steps", "finetune_steps"),
                   ge1=("batch_size", "estimator_batch", "train_iters", "valid_iters", "source_samples",
                        "target_samples", "eval_samples"),
                   positive=("lr", "finetune_lr", "m"), fraction=("warmup", "estimator_share"))
    if args.estimator_share is not None and args.estimator_loss != "balanced":
        parser.error("--estimator-share needs --estimator-loss balanced")
    args.m = spec.default_m if args.m is None else args.m
    try:
        device = engine.recipe.select_device(args.device, amp=args.amp)
    except ValueError as err:
        parser.error(str(err))
    engine.state.seed_everything(args.seed)
    out = Path(args.out)
    with engine.outputs.OutputFolder(out):  # held for the whole run: a second run on the same --out is refused
        return _run(args, out, device)


def _run(args, out: Path, device) -> int:
    t_start = time.perf_counter()
    try:
        model, objective = engine.models.prepare_model(args.model, args.config, args.objective, args.m)
        multiple = model_spec(args.model).multiple(model)
        if args.crop[0] % multiple or args.crop[1] % multiple or min(args.crop) < multiple:
            raise ValueError(f"--crop must be positive multiples of {multiple} for {args.model} --config {args.config}")
        restored, saved = engine.models.restore_with_estimator(model, args.restore) if args.restore else (None, {})
    except (FileNotFoundError, ValueError) as err:
        raise engine.outputs.UserError(f"--restore {args.restore}: {err}" if args.restore else str(err)) from None
    estimator = (restored or EdgeEstimator()).to(device)
    model.to(device)
    crop = tuple(args.crop)
    source_raw = engine.build_dataset("synthetic", size=crop, num_samples=args.source_samples, seed=args.seed)
    source = engine.data.TrainingSet(source_raw, seed=args.seed)
    try:
        source[(0, 0)]  # one scene drawn before any work: a missing package (scikit-image) says so now
    except ImportError as err:
        raise engine.outputs.UserError(str(err)) from None
    # saved in the checkpoints: evaluate.py / predict.py --width auto show real pairs at this width
    # (a restored model keeps the width it was trained at, when its checkpoint says)
    args.scene_width = float(saved.get("scene_width") or source_raw.scene_width)
    # the estimator learns on source scenes the stereo model never saw (another generator seed)
    estimator_source = engine.data.TrainingSet(engine.build_dataset("synthetic", size=crop, num_samples=args.source_samples,
                                                               seed=args.seed + ESTIMATOR_SEED), seed=args.seed)
    target_raw = engine.build_dataset("synthetic_target", size=crop, num_samples=args.target_samples, seed=args.seed)
    held_out = engine.build_dataset("synthetic_target", split="val", size=crop, num_samples=args.eval_samples,
                                    seed=args.seed)
    print(f"DAPE on the synthetic domains: {args.model} ({args.config}), pre-training objective {args.objective}, "
          f"{crop[0]}x{crop[1]}, device {device}")
    # what every phase shares: the batch, the updates, amp, the edge-aware term
    phase = functools.partial(engine.TrainConfig, batch_size=args.batch_size, iters=args.train_iters, amp=args.amp,
                              edge_weight=args.edge_weight, edge_t=args.edge_t, seed=args.seed)

    # 1. pre-train the model on the source domain, then the edge estimator on the frozen model
    module = engine.TrainingModule(model, estimator, config=objective.config)
    if not args.restore:
        print(f"1a. pre-training the model on fresh source scenes ({args.pretrain_steps} steps)")
        stereo = engine.TrainingModule(model, config=objective.config).train()
        engine.recipe.freeze_bn(stereo)
        _train(stereo, source, phase, args.pretrain_steps, label="pre-train", device=device,
               objective=objective.config, lr=args.lr, warmup=args.warmup)
    if restored is not None:
        print(f"1. restored model and edge estimator from {args.restore}")
    else:
        what = f"{args.estimator_loss}" + (f", share {args.estimator_share:g}" if args.estimator_share else "")
        print(f"1b. training the edge estimator on the frozen model ({args.estimator_steps} steps, "
              f"estimator loss {what})")
        model.requires_grad_(False)
        module.train()
        engine.recipe.freeze_bn(model)  # the stereo model stays as it is; the estimator's BatchNorms train
        _train(module, estimator_source, phase, args.estimator_steps, label="estimator", device=device,
               params=list(estimator.parameters()), objective=objective.config, lr=args.lr,
               batch_size=args.estimator_batch, estimator_loss=args.estimator_loss if args.estimator_share is None
               else functools.partial(ESTIMATOR_LOSSES["balanced"], positive_share=args.estimator_share))
        model.requires_grad_(True)
    _save(out / "pretrained.pt", model, estimator, args, args.pretrain_steps)
    pretrained = copy.deepcopy(model.state_dict())

    model.eval(), estimator.eval()  # 2. pseudo labels for the target domain
    labels = engine.pseudo_labels.label_dataset(model, estimator, target_raw, out, iters=args.valid_iters, device=device,
                                  amp=args.amp)
    quality = engine.pseudo_labels.label_quality(labels, target_raw)
    print(f"2. pseudo labels for {len(target_raw)} target scenes in {labels}/ (edges >= 0.25 vs ground-truth "
          f"edges: precision {quality['precision']:.2f}, recall {quality['recall']:.2f})")
    # 3. fine-tune on sparse target ground truth, without and with the edge-aware loss
    finetune_config = dataclasses.replace(objective.config, low_res=False)
    target = engine.data.TrainingSet(target_raw, augmentor=None, seed=args.seed, edge_root=labels, sparsify=args.sparsify)
    density = float(target[(0, 0)]["valid"].float().mean())
    print(f"3. fine-tuning on sparse target ground truth ({args.sparsify} masks, ~{100 * density:.0f}% of pixels "
          f"kept), {args.finetune_steps} steps per arm")
    models, histories = {"pre-trained (source only)": (model, "pretrained.pt")}, {}
    for arm, use_edges, fname in (("fine-tuned: sparse gt", False, "finetuned_sparse.pt"),
                                  ("fine-tuned: sparse gt + DAPE edges", True, "finetuned_dape.pt")):
        net, _ = engine.models.prepare_model(args.model, args.config, objective, args.m)
        net.load_state_dict(pretrained)
        arm_module = engine.TrainingModule(net.to(device), config=finetune_config).train()
        engine.recipe.freeze_bn(arm_module)
        histories[arm] = _train(arm_module, target, phase, args.finetune_steps, label=arm.split(": ")[1],
                                device=device, objective=finetune_config, lr=args.finetune_lr, seed=args.seed + 1,
                                use_edges=use_edges)
        _save(out / fname, net, None, args, args.finetune_steps)
        models[arm] = (net, fname)
    # 4. evaluate on held-out target scenes with dense ground truth
    print(f"4. evaluating on {len(held_out)} held-out target scenes (dense ground truth)")
    results: Dict[str, Dict[str, float]] = {
        name: engine.evaluate(net, held_out, iters=args.valid_iters, device=device, amp=args.amp,
                              vis_dir=out / "images" / Path(fname).stem, num_vis=args.save_images,
                              estimator=estimator if i == 0 else None).metrics
        for i, (name, (net, fname)) in enumerate(models.items())}
    print(f"\n{engine.visuals.format_table(results, COLUMNS, first='model')}\n")
    a, b = results["fine-tuned: sparse gt"], results["fine-tuned: sparse gt + DAPE edges"]
    print(f"edge-aware loss: EPE on edges {a['px/edge/epe']:.3f} -> {b['px/edge/epe']:.3f} px, "
          f"flat {a['px/flat/epe']:.3f} -> {b['px/flat/epe']:.3f} px, all {a['px/epe']:.3f} -> {b['px/epe']:.3f} px "
          f"(small defaults: scale up with --pretrain-steps / --finetune-steps)")
    engine.outputs.write_json(out / "results.json", {"args": engine.state.config_dict(args),
                                            "pseudo_labels": {"dir": str(labels), **quality}, "results": results,
                                            "finetune_losses": histories, "seconds": time.perf_counter() - t_start})
    print(f"checkpoints: {out}/pretrained.pt, finetuned_sparse.pt, finetuned_dape.pt; "
          f"results: {out / 'results.json'}; images: {out / 'images'}/ ({time.perf_counter() - t_start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
