"""Speed of stepwise_loss against the loop style of published training code.

    python benchmarks/loss_speed.py [--repeats 15] [--threads 0] [--no-memory]

B = 2, N = 22 updates, 320x736 full resolution, 80x184 low resolution; forward +
backward, median over repeats. Rows:

* stepwise_loss (reference preset, all terms), predictions given as a list and
  as one stacked [N,B,1,H,W] tensor, and its plain autograd formulation
  (``implementation="autograd"``): the fused sweeps are the ``"auto"`` default only
  on the devices where this benchmark measured them faster (the CPU);
* the same objective written as the authors' train_stereo.py writes it (a Python
  loop over updates with boolean-mask ``x[valid].mean()``);
* the plain RAFT-Stereo/IGEV sequence loss in that loop style, and stepreg's
  sequence_loss (fused and plain);
* the memory-bandwidth floor: one ``P.clone()`` of an already stacked prediction
  tensor (one read and one write of the predictions).

Extra peak memory is measured as the peak RSS of one subprocess per variant,
during its first forward+backward, above its RSS once the inputs exist (the
gradients themselves included: one prediction stack, 40 MB); printed, not asserted.
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time

import torch
import torch.nn.functional as F

import stepreg

N, B, H, W, h, w = 22, 2, 320, 736, 80, 184
M_CLIP = 2.0


def make_inputs(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    gt = torch.rand(B, 1, H, W, generator=g) * 150 + 2
    gt[:, :, 100:110] = 250.0  # beyond max_disp
    valid = (torch.rand(B, H, W, generator=g) > 0.1).float()
    init = gt + torch.randn(B, 1, H, W, generator=g) * 20
    preds = torch.stack([gt + torch.randn(B, 1, H, W, generator=g) * (20.0 / (k + 1)) for k in range(N)])
    prevs = torch.stack([gt[..., ::4, ::4] / 4 + torch.randn(B, 1, h, w, generator=g) for _ in range(N)])
    deltas = torch.randn(N, B, 1, h, w, generator=g)
    return gt, valid, init, preds, prevs, deltas


def loop_objective(preds, init, gt, valid, prevs, deltas, m=M_CLIP, hh=0.5, gamma=0.9, max_disp=192):
    """SR-Stereo's loss in the style of its published training loop."""
    valid = ((valid >= 0.5) & (gt.abs().squeeze(1) < max_disp)).unsqueeze(1)
    n = len(preds)
    loss = 0.0
    wgt = torch.clamp(torch.pow((gt - init).abs(), -hh), 0, 1.5).detach()
    loss = loss + F.smooth_l1_loss((wgt * init)[valid], (wgt * gt)[valid])
    gt_low = F.interpolate(gt, size=(h, w), mode="bilinear", align_corners=False, antialias=True) / (W / w)
    valid_low = F.interpolate(valid.float(), size=(h, w), mode="bilinear", align_corners=False, antialias=True) > 0
    for i, (delta, prev) in enumerate(zip(deltas, prevs)):
        i_weight = (gamma ** (15 / (n - 1))) ** (n - i - 1)
        target = torch.clamp(gt_low - prev, -1.5 * m, 1.5 * m)
        loss = loss + i_weight * F.smooth_l1_loss(delta[valid_low], target[valid_low])
    for i in range(n):
        i_weight = (gamma ** (15 / (n - 1))) ** (n - i - 1)
        wgt = torch.clamp(torch.pow((gt - preds[i]).abs(), -hh), 0, 1.5).detach()
        prev = init if i == 0 else preds[i - 1]
        target = prev + torch.clamp(gt - prev, -6 * m, 6 * m)
        i_loss = (wgt * (preds[i] - target.detach())).abs()
        loss = loss + i_weight * i_loss[valid].mean()
    return loss


def loop_sequence_loss(preds, gt, valid, gamma=0.9, max_disp=700):
    """RAFT-Stereo's sequence loss in its published loop style."""
    valid = ((valid >= 0.5) & (gt.abs().squeeze(1) < max_disp)).unsqueeze(1)
    n = len(preds)
    loss = 0.0
    for i in range(n):
        i_weight = (gamma ** (15 / (n - 1))) ** (n - i - 1)
        loss = loss + i_weight * (preds[i] - gt).abs()[valid].mean()
    return loss


def variants():
    ref = stepreg.StepwiseConfig.reference("igev_stereo")

    def setup():
        gt, valid, init, preds, prevs, deltas = make_inputs()
        return dict(gt=gt, valid=valid, init=init, preds=preds, prevs=prevs, deltas=deltas)

    def leaves(x, stacked):
        init = x["init"].clone().requires_grad_()
        deltas = x["deltas"].clone().requires_grad_()
        if stacked:
            preds = x["preds"].clone().requires_grad_()
        else:
            preds = [p.clone().requires_grad_() for p in x["preds"].unbind(0)]
        return init, preds, deltas

    def run_stepwise(stacked, implementation="auto"):
        def prepare(x):
            return leaves(x, stacked)

        def run(x, state):
            init, preds, deltas = state
            out = stepreg.stepwise_loss(preds, x["gt"], x["valid"], init=init, prevs=x["prevs"],
                                        deltas=deltas, config=ref, implementation=implementation)
            out.backward()
        return prepare, run

    def run_loop_objective():
        def prepare(x):
            return leaves(x, False)

        def run(x, state):
            init, preds, deltas = state
            loop_objective(preds, init, x["gt"], x["valid"], x["prevs"].unbind(0), deltas.unbind(0)).backward()
        return prepare, run

    def run_loop_seq():
        def prepare(x):
            return leaves(x, False)

        def run(x, state):
            loop_sequence_loss(state[1], x["gt"], x["valid"]).backward()
        return prepare, run

    def run_seq(implementation="auto"):
        def prepare(x):
            return leaves(x, False)

        def run(x, state):
            stepreg.sequence_loss(state[1], x["gt"], x["valid"], implementation=implementation).backward()
        return prepare, run

    def run_floor():
        def prepare(x):
            return x["preds"]

        def run(x, state):
            state.clone()
        return prepare, run

    return {
        "stepwise_loss (reference, list)": (setup, *run_stepwise(False)),
        "stepwise_loss (reference, stacked)": (setup, *run_stepwise(True)),
        "stepwise_loss (reference, list, plain autograd)": (setup, *run_stepwise(False, "autograd")),
        "loop objective (authors' style)": (setup, *run_loop_objective()),
        "sequence_loss (stepreg)": (setup, *run_seq()),
        "sequence_loss (stepreg, plain autograd)": (setup, *run_seq("autograd")),
        "loop sequence loss (upstream style)": (setup, *run_loop_seq()),
        "floor: P.clone()": (setup, *run_floor()),
    }


def time_variant(name, repeats):
    setup, prepare, run = variants()[name]
    x = setup()
    times = []
    for i in range(repeats + 2):
        state = prepare(x)
        t0 = time.perf_counter()
        run(x, state)
        dt = time.perf_counter() - t0
        if i >= 2:
            times.append(dt)
        del state
    return statistics.median(times)


def _status_mb(field: str) -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    raise RuntimeError(f"{field} not in /proc/self/status")


def memory_child(name: str) -> None:
    """Peak RSS of a first forward+backward above the RSS once the inputs exist
    (Linux). A first call in a fresh process: nothing is served from memory that
    an earlier call freed, so every buffer the variant needs is counted, its
    gradients included."""
    setup, prepare, run = variants()[name]
    x = setup()
    state = prepare(x)
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # reset the peak (VmHWM) to the current RSS
    before = _status_mb("VmRSS")
    run(x, state)
    print(json.dumps({"extra_peak_mb": _status_mb("VmHWM") - before}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--no-memory", action="store_true")
    ap.add_argument("--memory-child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.memory_child:
        memory_child(args.memory_child)
        return
    names = list(variants())
    # Interleave the variants so that load on a shared machine hits all of them alike.
    samples = {n: [] for n in names}
    rounds = 3
    for _ in range(rounds):
        for n in names:
            samples[n].append(time_variant(n, max(1, args.repeats // rounds)))
    med = {n: statistics.median(v) for n, v in samples.items()}
    mem = {}
    if not args.no_memory:
        for n in names:
            out = subprocess.run([sys.executable, __file__, "--memory-child", n, "--threads", str(args.threads)],
                                 capture_output=True, text=True, check=True)
            mem[n] = json.loads(out.stdout.strip().splitlines()[-1])["extra_peak_mb"]
    stack_mb = N * B * H * W * 4 / 2**20
    loop_obj = med["loop objective (authors' style)"]
    loop_seq = med["loop sequence loss (upstream style)"]
    floor = med["floor: P.clone()"]
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; B={B} N={N} {H}x{W} (low {h}x{w}); "
          f"forward+backward, median of {rounds} rounds x {max(1, args.repeats // rounds)} runs; "
          f"one prediction stack = {stack_mb:.0f} MB")
    print("| variant | ms | / loop objective | / loop sequence loss | / floor | extra peak MB |")
    print("|---|---:|---:|---:|---:|---:|")
    for n in names:
        m = f"{mem[n]:.0f}" if n in mem and not n.startswith("floor") else "-"
        print(f"| {n} | {med[n] * 1e3:.1f} | {med[n] / loop_obj:.3f} | {med[n] / loop_seq:.3f} | "
              f"{med[n] / floor:.2f} | {m} |")


if __name__ == "__main__":
    main()
