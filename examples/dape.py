"""The whole DAPE pipeline on the procedural source / target domains, in one program.

    python examples/dape.py                      # tiny RAFT-Stereo, ~15 minutes on a 2-core CPU
    python examples/dape.py --model igev_stereo --pretrain-steps 2000 --finetune-steps 1000

1. **Pre-train** the stereo model on the synthetic *source* domain (dense
   ground truth, the demo's recipe), then DAPE's EdgeEstimator **separately, on
   the frozen model** (``--estimator-steps`` on source scenes the model never
   saw; it reads IGEV-Stereo's init disparity, or RAFT-Stereo's detached final
   prediction). ``--estimator-loss balanced`` (default) trains it with
   ``stepreg.dape.edge_estimator_bce_loss`` (class-weighted BCE,
   ``--estimator-share``), ``authors`` with their SmoothL1
   ``stepreg.dape.edge_estimator_loss`` (the reference; at this scale its
   outputs rarely reach the pseudo-label threshold). ``--restore CKPT`` starts
   from a checkpoint instead (its estimator too, if it has one; otherwise only
   the estimator is trained).
2. **Pseudo labels**: the pre-trained pair writes an edge PNG per image of the
   synthetic *target* domain (``stepreg.engine.label_dataset``, over the tool
   ``stepreg-pseudo-labels`` runs: ``stepreg.engine.generate_pseudo_labels``),
   scored against the target's ground-truth edges (precision / recall of
   edge >= 0.25).
3. **Fine-tune** on the target domain's *sparse* ground truth (thinned with
   ``stepreg.dape.sparsify``: edge pixels dropped, half the rest kept; the same
   masks for both arms), twice from the same weights with the same data order:
   without and with the edge-aware loss (``stepreg.dape.edge_aware_loss`` on
   init + predictions). The low-resolution clip term is off in both, as the
   authors do when fine-tuning.
4. **Evaluate** the pre-trained and both fine-tuned models on held-out target
   scenes with dense ground truth: all pixels, pixels on ground-truth disparity
   edges and flat pixels; print a table and write ``OUT/results.json``.

Outputs under ``--out`` (default ``runs/dape``): ``pretrained.pt``,
``finetuned_sparse.pt``, ``finetuned_dape.pt`` (stepreg checkpoints, usable with
examples/evaluate.py and predict.py), ``pseudo_labels/``, ``results.json`` and
PNGs per model under ``images/``.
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
from stepreg.adapters import model_names, model_spec, read_checkpoint, spec_for
from stepreg.dape import EdgeEstimator

ESTIMATOR_SEED = 1000  # generator seed offset of the estimator's source scenes

COLUMNS = (
    ("EPE", "px/epe"), ("EPE edge", "px/edge/epe"), ("EPE flat", "px/flat/epe"),
    (">3px%", "px/bad3"), (">3px% edge", "px/edge/bad3"), (">3px% flat", "px/flat/bad3"),
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 2)[2],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", choices=model_names(), default="raft_stereo")
    p.add_argument("--config", default="tiny", metavar="PRESET", help="config preset (tiny)")
    p.add_argument("--objective", choices=tuple(engine.OBJECTIVES), default="ros_dcb",
                   help="pre-training objective (ros_dcb)")
    p.add_argument("--m", type=float, default=None)
    p.add_argument("--restore", default=None, metavar="CKPT", help="skip pre-training: start from this checkpoint")
    p.add_argument("--pretrain-steps", type=int, default=360, help="stereo pre-training steps (360, as the demo)")
    p.add_argument("--estimator-steps", type=int, default=600,
                   help="edge-estimator steps on the frozen pre-trained model (600)")
    p.add_argument("--estimator-loss", choices=tuple(engine.ESTIMATOR_LOSSES), default="balanced",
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
    p.add_argument("--sparsify", choices=engine.SPARSIFY_MODES, default="fixed", help="fixed (default) or fresh masks")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--amp", choices=engine.AMP_MODES, default="off")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--save-images", type=int, default=2, metavar="K", help="PNGs of the first K evaluation scenes")
    p.add_argument("--out", default="runs/dape", metavar="DIR")
    return p


def _fit(module, dataset, *, steps, config, args, device, lr, seed, label, use_edges=True,
         params=None, estimator_loss="authors", warmup=0.01) -> List[float]:
    """Train ``module`` for ``steps`` steps (:func:`stepreg.engine.fit`); returns the per-step total losses."""
    if steps < 1:
        return []
    losses: List[float] = []
    every = max(1, steps // 5)
    log = engine.LossLog(every)
    t0 = time.perf_counter()

    def report(step: int, result: engine.StepResult) -> None:
        losses.append(result.parts["total"])
        log(step, result)
        if step % every == 0 or step == steps:
            log.flush(step)
            parts = " ".join(f"{k} {log.last[k]:.3f}" for k in ("full", "clip", "edge", "estimator") if log.last.get(k))
            print(f"  [{label}] step {step:>4d}/{steps} | loss {log.last['total']:.3f} ({parts}) | "
                  f"{(time.perf_counter() - t0) / step:.2f} s/step", flush=True)

    engine.fit(module, dataset, config=config, steps=steps, batch_size=args.batch_size, iters=args.train_iters,
               lr=lr, warmup=warmup, params=params, device=device, amp=args.amp, seed=seed, use_edges=use_edges,
               edge_weight=args.edge_weight, edge_t=args.edge_t, estimator_loss=estimator_loss, hooks=[report])
    return losses


def _estimator_loss(args):
    """The ``estimator_loss`` for :func:`stepreg.engine.fit` that the flags name."""
    if args.estimator_loss == "balanced" and args.estimator_share is not None:
        return functools.partial(engine.ESTIMATOR_LOSSES["balanced"], positive_share=args.estimator_share)
    return args.estimator_loss


def _save(path: Path, model, estimator, args, step: int) -> None:
    state = {"model": model.state_dict(), "step": step, "config": engine.config_dict(args)}
    if estimator is not None:
        state["edge_estimator"] = estimator.state_dict()
    engine.save_checkpoint(path, **state)


def main(argv: Optional[List[str]] = None) -> int:
    return engine.run_program(lambda: _main(argv))


def _main(argv: Optional[List[str]]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    spec = model_spec(args.model)
    if args.config not in spec.presets:
        parser.error(f"--config must be one of {', '.join(spec.presets)} for {args.model}")
    for name in ("pretrain_steps", "estimator_steps", "finetune_steps"):
        if getattr(args, name) < 0:
            parser.error(f"--{name.replace('_', '-')} must be >= 0")
    if args.estimator_share is not None:
        if args.estimator_loss != "balanced":
            parser.error("--estimator-share needs --estimator-loss balanced")
        if not 0.0 < args.estimator_share < 1.0:
            parser.error("--estimator-share must be in (0, 1)")
    if not 0.0 < args.warmup < 1.0:
        parser.error(f"--warmup must be a fraction in (0, 1), got {args.warmup}")
    for name in ("batch_size", "estimator_batch", "train_iters", "valid_iters", "source_samples", "target_samples",
                 "eval_samples"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    args.m = spec.default_m if args.m is None else args.m
    try:
        device = engine.select_device(args.device, amp=args.amp)
    except ValueError as err:
        parser.error(str(err))
    engine.seed_everything(args.seed)
    out = Path(args.out)
    with engine.OutputFolder(out):  # held for the whole run: a second run on the same --out is refused
        return _run(args, out, device)


def _run(args, out: Path, device) -> int:
    t_start = time.perf_counter()

    try:
        model, objective = engine.prepare_model(args.model, args.config, args.objective, args.m)
        multiple = spec_for(model).multiple(model)
        if args.crop[0] % multiple or args.crop[1] % multiple:
            raise ValueError(f"--crop must be multiples of {multiple} for {args.model} --config {args.config}")
        estimator = EdgeEstimator()
        have_estimator, restored_width = False, None
        if args.restore:
            saved = read_checkpoint(args.restore)  # read once: the model's weights and the estimator's
            result = engine.restore_weights(model, saved)
            est_state = saved.get("edge_estimator") if isinstance(saved, dict) else None
            est_state = est_state or result.edge_estimator
            if est_state:
                estimator = engine.load_estimator(est_state)  # ValueError when its tensors do not fit
                engine.check_finite_weights(estimator.state_dict(), f"{args.restore}'s edge estimator")
                have_estimator = True
            restored_config = saved.get("config") if isinstance(saved, dict) else None
            if restored_config is not None:
                engine.check_saved_config(restored_config, args.restore)
            restored_width = (restored_config or {}).get("scene_width")
    except (FileNotFoundError, ValueError) as err:
        raise engine.UserError(f"--restore {args.restore}: {err}" if args.restore else str(err)) from None
    model.to(device)
    estimator.to(device)
    crop = tuple(args.crop)
    source_raw = engine.build_dataset("synthetic", size=crop, num_samples=args.source_samples, seed=args.seed)
    source = engine.TrainingSet(source_raw, seed=args.seed)
    try:
        source[(0, 0)]  # one scene drawn before any work: a missing package (scikit-image) says so now
    except ImportError as err:
        raise engine.UserError(str(err)) from None
    # saved in the checkpoints: evaluate.py / predict.py --width auto show real pairs at this width
    # (a restored model keeps the width it was trained at, when its checkpoint says)
    args.scene_width = float(restored_width or source_raw.scene_width)
    # the estimator learns on source scenes the stereo model never saw (another generator seed)
    estimator_source = engine.TrainingSet(engine.build_dataset("synthetic", size=crop, num_samples=args.source_samples,
                                                               seed=args.seed + ESTIMATOR_SEED), seed=args.seed)
    target_raw = engine.build_dataset("synthetic_target", size=crop, num_samples=args.target_samples, seed=args.seed)
    held_out = engine.build_dataset("synthetic_target", split="val", size=crop, num_samples=args.eval_samples,
                               seed=args.seed)
    print(f"DAPE on the synthetic domains: {args.model} ({args.config}), pre-training objective {args.objective}, "
          f"{crop[0]}x{crop[1]}, device {device}")

    # 1. pre-train the model on the source domain, then the edge estimator on the frozen model
    module = engine.TrainingModule(model, estimator, config=objective.config)
    if not args.restore:
        print(f"1a. pre-training the model on fresh source scenes ({args.pretrain_steps} steps)")
        stereo = engine.TrainingModule(model, config=objective.config)
        stereo.train()
        engine.freeze_bn(stereo)
        _fit(stereo, source, steps=args.pretrain_steps, config=objective.config, args=args, device=device,
             lr=args.lr, warmup=args.warmup, seed=args.seed, label="pre-train")
    if have_estimator:
        print(f"1. restored model and edge estimator from {args.restore}")
    else:
        what = f"{args.estimator_loss}" + (f", share {args.estimator_share:g}" if args.estimator_share else "")
        print(f"1b. training the edge estimator on the frozen model ({args.estimator_steps} steps, "
              f"estimator loss {what})")
        model.requires_grad_(False)
        module.train()
        engine.freeze_bn(model)  # the stereo model stays as it is; the estimator's BatchNorms train
        est_args = argparse.Namespace(**{**vars(args), "batch_size": args.estimator_batch})
        _fit(module, estimator_source, steps=args.estimator_steps, config=objective.config, args=est_args,
             device=device, lr=args.lr, seed=args.seed, label="estimator", params=list(estimator.parameters()),
             estimator_loss=_estimator_loss(args))
        model.requires_grad_(True)
    _save(out / "pretrained.pt", model, estimator, args, args.pretrain_steps)
    pretrained = copy.deepcopy(model.state_dict())

    # 2. pseudo labels for the target domain
    model.eval(), estimator.eval()
    labels = engine.label_dataset(model, estimator, target_raw, out, iters=args.valid_iters, device=device,
                                  amp=args.amp)
    quality = engine.label_quality(labels, target_raw)
    print(f"2. pseudo labels for {len(target_raw)} target scenes in {labels}/ (edges >= 0.25 vs ground-truth "
          f"edges: precision {quality['precision']:.2f}, recall {quality['recall']:.2f})")

    # 3. fine-tune on sparse target ground truth, without and with the edge-aware loss
    finetune_config = dataclasses.replace(objective.config, low_res=False)
    target = engine.TrainingSet(target_raw, augmentor=None, seed=args.seed, edge_root=labels, sparsify=args.sparsify)
    probe = target[(0, 0)]
    density = float(probe["valid"].float().mean())
    print(f"3. fine-tuning on sparse target ground truth ({args.sparsify} masks, ~{100 * density:.0f}% of pixels "
          f"kept), {args.finetune_steps} steps per arm")
    models = {"pre-trained (source only)": (model, "pretrained.pt")}
    histories = {}
    for arm, use_edges, fname in (("fine-tuned: sparse gt", False, "finetuned_sparse.pt"),
                                  ("fine-tuned: sparse gt + DAPE edges", True, "finetuned_dape.pt")):
        net, _ = engine.prepare_model(args.model, args.config, objective, args.m)
        net.load_state_dict(pretrained)
        net.to(device)
        arm_module = engine.TrainingModule(net, config=finetune_config)
        arm_module.train()
        engine.freeze_bn(arm_module)
        histories[arm] = _fit(arm_module, target, steps=args.finetune_steps, config=finetune_config, args=args,
                               device=device, lr=args.finetune_lr, seed=args.seed + 1, label=arm.split(": ")[1],
                               use_edges=use_edges)
        _save(out / fname, net, None, args, args.finetune_steps)
        models[arm] = (net, fname)

    # 4. evaluate on held-out target scenes with dense ground truth
    print(f"4. evaluating on {len(held_out)} held-out target scenes (dense ground truth)")
    results: Dict[str, Dict[str, float]] = {}
    for i, (name, (net, fname)) in enumerate(models.items()):
        res = engine.evaluate(net, held_out, iters=args.valid_iters, device=device, amp=args.amp,
                       vis_dir=out / "images" / Path(fname).stem, num_vis=args.save_images,
                       estimator=estimator if i == 0 else None)
        results[name] = res.metrics
    table = engine.format_table(results, COLUMNS, first="model")
    print()
    print(table)
    print()
    a, b = results["fine-tuned: sparse gt"], results["fine-tuned: sparse gt + DAPE edges"]
    print(f"edge-aware loss: EPE on edges {a['px/edge/epe']:.3f} -> {b['px/edge/epe']:.3f} px, "
          f"flat {a['px/flat/epe']:.3f} -> {b['px/flat/epe']:.3f} px, all {a['px/epe']:.3f} -> {b['px/epe']:.3f} px "
          f"(small defaults: scale up with --pretrain-steps / --finetune-steps)")
    summary = {"args": engine.config_dict(args), "pseudo_labels": {"dir": str(labels), **quality},
               "results": results, "finetune_losses": histories, "seconds": time.perf_counter() - t_start}
    engine.write_json(out / "results.json", summary)
    print(f"checkpoints: {out}/pretrained.pt, finetuned_sparse.pt, finetuned_dape.pt; "
          f"results: {out / 'results.json'}; images: {out / 'images'}/ ({time.perf_counter() - t_start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
