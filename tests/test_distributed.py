"""count_reduce: per-rank losses whose averaged gradients equal the whole batch's."""
import torch

import stepreg
from stepreg.dape import edge_aware_loss
from stepreg.distributed import inverse_count, mean_count


def test_mean_count_is_identity_without_process_group():
    c = torch.tensor(7.0)
    assert mean_count(c) is c
    assert inverse_count(torch.tensor(0)).item() == 1.0
    assert inverse_count(torch.tensor(4), lambda x: x / 2).item() == 0.5


def test_simulated_two_ranks_equal_one_process_on_sparse_gt():
    g = torch.Generator().manual_seed(0)
    B, N, H, W = 4, 3, 32, 64
    gt = torch.rand(B, 1, H, W, generator=g) * 80 + 1
    valid = torch.rand(B, 1, H, W, generator=g) > torch.tensor([0.1, 0.5, 0.9, 0.7]).view(B, 1, 1, 1)
    preds = torch.stack([gt + torch.randn(B, 1, H, W, generator=g) * 9 for _ in range(N)])
    prevs = torch.rand(N, B, 1, H // 4, W // 4, generator=g) * 20
    deltas = torch.randn(N, B, 1, H // 4, W // 4, generator=g)
    edge = torch.rand(B, 1, H, W, generator=g)
    cfg = stepreg.StepwiseConfig.paper("igev_stereo")

    def loss(sl, reduce):
        p = preds[:, sl].clone().requires_grad_()
        d = deltas[:, sl].clone().requires_grad_()
        out = stepreg.stepwise_loss(p, gt[sl], valid[sl], init=preds[0, sl], prevs=prevs[:, sl], deltas=d,
                                    config=cfg, count_reduce=reduce, return_terms=True)
        total = out.total + edge_aware_loss(p, edge[sl], count_reduce=reduce)
        total.backward()
        return total, p.grad, d.grad

    whole = loss(slice(0, B), None)
    ranks = [slice(0, 2), slice(2, 4)]
    # Each rank's counts in call order, recorded by a first pass; then
    # all_reduce(SUM) / world_size is simulated by averaging with the other rank's.
    recorded = []
    for sl in ranks:
        rec = []
        loss(sl, lambda c, rec=rec: (rec.append(c.clone()), c)[1])
        recorded.append(rec)
    parts = []
    for r, sl in enumerate(ranks):
        others = [c.clone() for c in recorded[1 - r]]
        parts.append(loss(sl, lambda c, others=others: (c + others.pop(0)) / 2))
    # DDP averages gradients over ranks; ranks hold disjoint slices of the batch
    grad_p = torch.cat([parts[0][1][:, 0:2], parts[1][1][:, 0:2]], dim=1) / 2
    grad_d = torch.cat([parts[0][2][:, 0:2], parts[1][2][:, 0:2]], dim=1) / 2
    torch.testing.assert_close(grad_p, whole[1], rtol=1e-5, atol=1e-9)
    torch.testing.assert_close(grad_d, whole[2], rtol=1e-5, atol=1e-9)
    torch.testing.assert_close((parts[0][0] + parts[1][0]) / 2, whole[0], rtol=1e-5, atol=0)
