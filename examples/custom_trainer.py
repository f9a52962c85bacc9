"""Plug stepreg into your own training loop.

A toy iterative stereo model (a correlation volume, a soft-argmin initial
disparity and a small convolutional update applied N times at 1/4 resolution)
is trained on random-dot stereo pairs made on the fly, with SR-Stereo's
stepwise objective. Each training step prints the loss parts.

    python examples/custom_trainer.py [--steps 60] [--iters 6] [--preset paper]

Runs in well under a minute on a laptop CPU.
"""
from __future__ import annotations

import argparse
import time

import torch
import torch.nn.functional as F
from torch import nn

import stepreg


def random_dot_pair(batch: int, height: int, width: int, max_disp: float, generator: torch.Generator):
    """Random-dot stereo: a slanted background and a nearer rectangle.

    Returns left, right [B,3,H,W] in 0-255 and the left view's positive
    disparity [B,1,H,W] in pixels (left(x) = right(x - d)).
    """
    ys = torch.linspace(0, 1, height).view(1, 1, height, 1)
    xs = torch.linspace(0, 1, width).view(1, 1, 1, width)
    a, b, c = (torch.rand(3, batch, 1, 1, 1, generator=generator) * torch.tensor([0.3, 0.2, 0.2]).view(3, 1, 1, 1, 1))
    disp = max_disp * (0.1 + a + b * xs + c * ys)
    y0, x0 = (torch.rand(2, batch, generator=generator) * 0.5).unbind(0)
    box = ((ys >= y0.view(-1, 1, 1, 1)) & (ys < y0.view(-1, 1, 1, 1) + 0.4)
           & (xs >= x0.view(-1, 1, 1, 1) + 0.1) & (xs < x0.view(-1, 1, 1, 1) + 0.45))
    disp = torch.where(box, torch.full_like(disp, 0.9 * max_disp), disp)
    right = (torch.rand(batch, 1, height, width, generator=generator) > 0.5).float().repeat(1, 3, 1, 1) * 255
    right = F.avg_pool2d(right, 3, 1, 1)  # soft dots
    # left(x) = right(x - d): sample the right image at x - d(x)
    gx = (torch.arange(width).view(1, 1, width) - disp[:, 0]) / (width - 1) * 2 - 1
    gy = torch.linspace(-1, 1, height).view(1, height, 1).expand_as(gx)
    left = F.grid_sample(right, torch.stack([gx, gy], dim=-1), align_corners=True, padding_mode="border")
    return left, right, disp


class ToyIterativeStereo(nn.Module):
    """A tiny model with the structure the objective expects.

    forward returns a dict: ``init`` full-resolution initial disparity
    [B,1,H,W]; ``preds`` N full-resolution predictions; ``prevs`` / ``deltas``
    the low-resolution (1/4) disparity before each update and the update itself,
    all positive disparity in pixels of their own resolution.
    """

    def __init__(self, max_disp_low: int = 16, radius: int = 3, hidden: int = 32) -> None:
        super().__init__()
        self.max_disp_low, self.radius = max_disp_low, radius
        self.fnet = nn.Sequential(
            nn.Conv2d(3, 32, 5, stride=2, padding=2), nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(32, 32, 3, padding=1),
        )
        self.update = nn.Sequential(
            nn.Conv2d(2 * radius + 1 + 1 + hidden, hidden, 3, padding=1), nn.ReLU(),
            nn.Conv2d(hidden, hidden + 1, 3, padding=1),
        )
        self.hidden = hidden

    def _volume(self, fl, fr):
        vols = [(fl * F.pad(fr, (d, 0))[..., : fr.shape[-1]]).mean(1) for d in range(self.max_disp_low)]
        return torch.stack(vols, 1)  # [B, D, h, w]

    def _lookup(self, vol, disp):
        offsets = torch.arange(-self.radius, self.radius + 1, device=vol.device).view(1, -1, 1, 1)
        pos = (disp + offsets).clamp(0, vol.shape[1] - 1)
        lo = pos.floor().long()
        hi = (lo + 1).clamp_max(vol.shape[1] - 1)
        frac = pos - lo
        return vol.gather(1, lo) * (1 - frac) + vol.gather(1, hi) * frac

    def forward(self, left, right, iters: int = 6):
        fl, fr = self.fnet(left / 127.5 - 1), self.fnet(right / 127.5 - 1)
        vol = self._volume(fl, fr)
        d_idx = torch.arange(vol.shape[1], device=vol.device, dtype=vol.dtype).view(1, -1, 1, 1)
        disp = (vol.softmax(1) * d_idx).sum(1, keepdim=True)  # soft-argmin -> [B,1,h,w]
        up = lambda d: 4 * F.interpolate(d, scale_factor=4, mode="bilinear", align_corners=False)
        init = up(disp)
        net = torch.zeros(disp.shape[0], self.hidden, *disp.shape[-2:], device=disp.device)
        preds, prevs, deltas = [], [], []
        for _ in range(iters):
            disp = disp.detach()  # as RAFT-Stereo: no gradient across updates
            out = self.update(torch.cat([self._lookup(vol, disp), disp / self.max_disp_low, net], 1))
            net, delta = torch.tanh(out[:, :-1]), out[:, -1:]
            prevs.append(disp)
            deltas.append(delta)
            disp = disp + delta
            preds.append(up(disp))
        return dict(init=init, preds=preds, prevs=prevs, deltas=deltas)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--iters", type=int, default=4)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--preset", choices=["paper", "reference", "baseline"], default="paper")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    torch.manual_seed(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    model = ToyIterativeStereo()
    opt = torch.optim.AdamW(model.parameters(), lr=4e-3, weight_decay=1e-5)
    # m = 2 (as for IGEV-Stereo): each update is asked to move at most 12 px at full resolution.
    config = getattr(stepreg.StepwiseConfig, args.preset)(m=2.0, max_disp=192.0)
    print(f"objective: StepwiseConfig.{args.preset}(m=2.0, max_disp=192.0)")
    t0 = time.time()
    first = last = None
    for step in range(1, args.steps + 1):
        left, right, gt = random_dot_pair(args.batch, 64, 128, max_disp=60.0, generator=gen)
        out = model(left, right, iters=args.iters)
        loss = stepreg.stepwise_loss(out["preds"], gt, init=out["init"], prevs=out["prevs"],
                                     deltas=out["deltas"], config=config, return_terms=True)
        opt.zero_grad()
        loss.total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        epe = (out["preds"][-1] - gt).abs().mean().item()
        first = first if first is not None else loss.total.item()
        last = loss.total.item() if last is None else 0.8 * last + 0.2 * loss.total.item()
        if step == 1 or step % 5 == 0:
            print(f"step {step:3d}  total {loss.total.item():7.3f}  init {loss.init.item():6.3f}  "
                  f"clip {loss.clip.item():6.3f}  full {loss.full.item():6.3f}  epe {epe:6.2f} px")
    print(f"done in {time.time() - t0:.1f} s: loss {first:.3f} at step 1 -> {last:.3f} (running mean) at step {args.steps}")


if __name__ == "__main__":
    main()
