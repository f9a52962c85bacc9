"""Does DAPE's edge estimator fire? Pre-train it on a frozen stereo model, measure its pseudo labels.

    python benchmarks/edge_probe.py --checkpoint runs/demo/checkpoint.pt --loss authors balanced focal

A separate pre-training stage (as the authors do on SceneFlow, here on the
synthetic source domain): the stereo model is frozen, its test-mode prediction
(``--iters`` updates) is computed once for ``--train-scenes`` source scenes,
and a fresh :class:`stepreg.dape.EdgeEstimator` is trained on ``(prediction,
left image)`` against the ground truth's edges (``edge_target(gt)``, soft with
sharpness 10 as the authors' loss uses) with one of the losses:

* ``authors``: :func:`stepreg.dape.edge_estimator_loss` (SmoothL1 beta 1 on
  the [0, 1] soft target; the reference);
* ``balanced``: :func:`stepreg.dape.edge_estimator_bce_loss` with
  ``positive_share=0.5``: class-balanced binary cross-entropy, positives (soft
  target >= 0.5) and negatives weighted to equal total weight;
* ``focal``: focal BCE (gamma 2) with the same class balancing;
* ``share20``: ``edge_estimator_bce_loss`` with positives carrying 20 % of the weight (calibrated so
  that the pseudo-label threshold 0.25 sits near the balanced loss's best-F1
  operating point: with edges ~8-10 % of pixels, a positive weight ~2.5);
* ``share10``: the same with 10 % (the share that the balanced loss's best-F1
  threshold on the *source* training scenes, 0.75, implies for t = 0.25).

Then on ``--eval-scenes`` held-out *target-domain* scenes the pseudo labels
(estimator output >= ``--t``, the authors' 0.25) are scored against the
ground truth's hard edges (Prewitt > 5, border zeroed): precision and recall.
The Prewitt edges of the prediction itself (no estimator) are scored as a
reference. One JSON line per loss to stdout.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Dict, List, Optional

import torch

from stepreg.dape import EdgeEstimator, edge_estimator_bce_loss, edge_estimator_loss, edge_target
from stepreg.data import SyntheticStereo
from stepreg.engine import load_model, predict


def focal_bce(edge_pred: torch.Tensor, gt: torch.Tensor, gamma: float = 2.0) -> torch.Tensor:
    """Class-balanced focal BCE (gamma 2) against the soft edges of ``gt``: positives
    (target >= 0.5) and negatives carry half the weight each."""
    target = edge_target(gt, sharpness=10.0).detach()
    p = edge_pred.float().clamp(1e-6, 1 - 1e-6)
    pt = torch.where(target >= 0.5, p, 1 - p)
    bce = -(target * torch.log(p) + (1 - target) * torch.log(1 - p)) * (1 - pt) ** gamma
    pos = target >= 0.5
    w = torch.where(pos, 0.5 / pos.sum().clamp(min=1), 0.5 / (~pos).sum().clamp(min=1))
    return (w * bce).sum()


def _bce(share: float):
    return lambda e, gt: edge_estimator_bce_loss(e, gt, None, positive_share=share, max_disp=float("inf"))


LOSSES = {
    "authors": lambda e, gt: edge_estimator_loss(e, gt, None, max_disp=float("inf")),
    "balanced": _bce(0.5),
    "focal": focal_bce,
    "share20": _bce(0.2),
    "share10": _bce(0.1),
}


@torch.no_grad()
def cache(model, ds, n: int, iters: int, batch: int = 8) -> Dict[str, torch.Tensor]:
    """Predictions, left images and ground truth of the first ``n`` items of ``ds``."""
    lefts, rights, gts = [], [], []
    for i in range(n):
        s = ds[i]
        lefts.append(s["left"])
        rights.append(s["right"])
        gts.append(s["disp"])
    left, right, gt = torch.stack(lefts), torch.stack(rights), torch.stack(gts)
    pred = torch.cat([predict(model, left[k:k + batch], right[k:k + batch], iters=iters)
                      for k in range(0, n, batch)])
    return {"pred": pred, "image": 2.0 * left / 255.0 - 1.0, "gt": gt}


def _pr(edge: torch.Tensor, truth: torch.Tensor, t: float):
    fired = edge >= t
    tp = float((fired & truth).sum())
    return tp / max(float(fired.sum()), 1.0), tp / max(float(truth.sum()), 1.0), float(fired.float().mean())


def precision_recall(edge: torch.Tensor, gt: torch.Tensor, t: float) -> Dict[str, float]:
    """Precision / recall of ``edge >= t`` against the hard edges of ``gt``, and the
    threshold of the best F1 (with its precision / recall): is the information there?"""
    truth = edge_target(gt) > 0.5
    precision, recall, fired = _pr(edge, truth, t)
    best = (0.0, t, precision, recall)
    for k in range(1, 20):
        p, r, _ = _pr(edge, truth, k / 20)
        f1 = 2 * p * r / max(p + r, 1e-9)
        best = max(best, (f1, k / 20, p, r))
    return {"precision": precision, "recall": recall, "fired_frac": fired, "edge_frac": float(truth.float().mean()),
            "max": float(edge.max()), "best_f1": best[0], "best_t": best[1], "best_precision": best[2],
            "best_recall": best[3]}


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--loss", nargs="+", choices=tuple(LOSSES), default=list(LOSSES))
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--iters", type=int, default=32, help="stereo updates of the frozen model's prediction")
    p.add_argument("--train-scenes", type=int, default=256)
    p.add_argument("--eval-scenes", type=int, default=64)
    p.add_argument("--size", type=int, nargs=2, default=None, help="scene size (default: the training crop)")
    p.add_argument("--t", type=float, default=0.25)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    loaded = load_model(args.checkpoint)
    model = loaded.model.eval()
    size = tuple(args.size or loaded.saved_config.get("crop") or (64, 128))
    t0 = time.perf_counter()
    train = cache(model, SyntheticStereo.source_domain(args.train_scenes, size=size, seed=7_000_001),
                  args.train_scenes, args.iters)
    held = cache(model, SyntheticStereo.target_domain(args.eval_scenes, size=size, seed=7_000_003),
                 args.eval_scenes, args.iters)
    print(json.dumps({"cache_s": round(time.perf_counter() - t0, 1), "size": list(size),
                      "prewitt_of_prediction": precision_recall(edge_target(held["pred"], sharpness=10.0),
                                                                held["gt"], args.t)}), flush=True)
    for name in args.loss:
        torch.manual_seed(args.seed)
        est = EdgeEstimator()
        opt = torch.optim.AdamW(est.parameters(), lr=args.lr, weight_decay=1e-5)
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, args.lr, args.steps + 10, pct_start=0.05)
        g = torch.Generator().manual_seed(args.seed)
        est.train()
        t1 = time.perf_counter()
        for step in range(args.steps):
            idx = torch.randint(0, args.train_scenes, (args.batch_size,), generator=g)
            edge = est(train["pred"][idx], train["image"][idx])
            loss = LOSSES[name](edge, train["gt"][idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
        est.eval()
        with torch.no_grad():
            edge = torch.cat([est(held["pred"][k:k + 16], held["image"][k:k + 16])
                              for k in range(0, args.eval_scenes, 16)])
            edge_src = torch.cat([est(train["pred"][k:k + 16], train["image"][k:k + 16]) for k in range(0, 64, 16)])
        print(json.dumps({"loss": name, "steps": args.steps, "train_s": round(time.perf_counter() - t1, 1),
                          "target_held_out": precision_recall(edge, held["gt"], args.t),
                          "source_train": precision_recall(edge_src, train["gt"][:64], args.t)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
