"""The plug-in promise on models nobody here wrote: descendant-shaped stand-ins
(tests/descendants.py), bare and inside DataParallel (no devices, and replicas in
threads), DDP (gloo, 2 processes) and torch.compile: every update recorded and
range-controlled, the sign taken from the model itself, clear refusals naming the
fix, and remove() restoring the outputs bit for bit."""
from __future__ import annotations

import os
import socket

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
import torch.nn.functional as F
from torch import nn

import descendants as D
import stepreg
from stepreg.adapters import attach_sru, load_checkpoint, wrap
from stepreg.adapters.spec import spec_for

torch.set_num_threads(1)  # one thread: the stand-ins' float sums do not depend on how the work is split

ITERS = 5
STANDINS = list(D.FAMILIES)
WRAPPERS = {
    "bare": lambda m: m,
    "dataparallel": lambda m: nn.DataParallel(m),  # no CUDA here: DataParallel calls the module itself
    "threads": lambda m: D.ThreadedDataParallel(m),  # DataParallel's replicas in two threads
}


def build(cls, seed=0):
    torch.manual_seed(seed)
    return cls()


def raw_disparity(model, cls, left, right):
    """What the model's own training output says the disparity is (by construction of the stand-in)."""
    out = model(left, right, iters=ITERS)
    preds = out[1] if isinstance(out, tuple) else out
    positive = D.FAMILIES[cls][1]
    return [p if positive else -p for p in preds]


@pytest.mark.parametrize("wrapper", list(WRAPPERS))
@pytest.mark.parametrize("cls", STANDINS, ids=lambda c: c.__name__)
def test_every_update_recorded_with_the_models_own_sign(cls, wrapper):
    model = build(cls)
    assert spec_for(model).name == D.FAMILIES[cls][0]  # recognised by structure, not class name
    left, right = D.images()
    with torch.no_grad():
        expected = raw_disparity(model, cls, left, right)
        out = wrap(WRAPPERS[wrapper](model))(left, right, iters=ITERS)
    assert len(out.preds) == len(out.prevs) == len(out.deltas) == ITERS
    for k in range(ITERS - 1):  # prevs[k+1] = prevs[k] + deltas[k], in batch order after gathering
        torch.testing.assert_close(out.prevs[k + 1], out.prevs[k] + out.deltas[k], atol=1e-5, rtol=0)
    for a, b in zip(out.preds, expected):  # positive disparity, whatever the model returns
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    assert out.prevs[0].shape == (2, 1, D.H // D.FACTOR, D.W // D.FACTOR) and out.factor == D.FACTOR


@pytest.mark.parametrize("wrapper", list(WRAPPERS))
@pytest.mark.parametrize("cls", STANDINS, ids=lambda c: c.__name__)
def test_sru_covers_every_update_and_remove_restores_bit_for_bit(cls, wrapper):
    model = build(cls).train()
    net = WRAPPERS[wrapper](model)
    left, right = D.images(1)
    with torch.no_grad():
        before = net(left, right, iters=ITERS)
    handle = attach_sru(net, m=0.01)  # a small m: every unconstrained update exceeds the bound
    calls = []
    model.sru.register_forward_hook(lambda unit, *a: calls.append(id(unit)))
    assert "sru.conv3.weight" in net.state_dict() or "module.sru.conv3.weight" in net.state_dict()
    assert {id(p) for p in model.sru.parameters()} <= {id(p) for p in net.parameters()}
    out = wrap(net)(left, right, iters=ITERS)
    replicas = D.ThreadedDataParallel.REPLICAS if wrapper == "threads" else 1
    assert len(calls) == ITERS * replicas  # SRU coverage = the number of updates, over every update block
    if wrapper == "threads":  # each replica calls its own copy of the SRU, not the original
        assert len(set(calls)) == replicas and id(model.sru) not in calls
    assert all(d.abs().max() <= 1.5 * 0.01 + 1e-6 for d in out.deltas)
    loss = stepreg.stepwise_loss(out, D.H * torch.ones(2, 1, D.H, D.W) / 8, config=stepreg.StepwiseConfig.paper(
        spec_for(model).name, m=0.01), return_terms=True)
    loss.total.backward()
    assert all(p.grad is not None for p in model.sru.parameters())
    handle.remove()
    assert not hasattr(model, "sru")
    with torch.no_grad():
        again = net(left, right, iters=ITERS)
    flat = lambda o: [t for t in (o if isinstance(o, list) else [o[0], *o[1]]) if isinstance(t, torch.Tensor)]
    assert all(torch.equal(a, b) for a, b in zip(flat(before), flat(again)))


def test_an_update_module_not_named_like_one_is_refused_with_the_fix_then_taken():
    model = build(D.MixerDescendant).train()
    left, right = D.images(2)
    with pytest.raises(ValueError, match=r"recorded 4 update\(s\) in \['update_block'\].*returned 5.*"
                                         r"update_blocks=\[\.\.\.\].*'mixer'"):
        wrap(model)(left, right, iters=ITERS)
    handle = attach_sru(model, m=0.01)
    with pytest.raises(ValueError, match=r"the SRU saw 4 update\(s\).*made 5.*update_blocks="):
        model(left, right, iters=ITERS)
    handle.remove()
    blocks = ["mixer", "update_block"]
    handle = attach_sru(model, m=0.01, update_blocks=blocks)
    out = wrap(model, update_blocks=blocks)(left, right, iters=ITERS)
    assert len(out.deltas) == ITERS and all(d.abs().max() <= 0.015 + 1e-6 for d in out.deltas)
    handle.remove()


def test_sign_given_explicitly_is_checked_and_an_unreadable_sign_refused():
    left, right = D.images(3)
    port = build(D.PositivePort)
    with pytest.raises(ValueError, match=r"output_sign=-1 \(given\) contradicts PositivePort's output_sign, which "
                                         r"was measured as 1"):
        wrap(port, output_sign=-1)  # refused before any training step
    assert torch.allclose(wrap(port, output_sign=1)(left, right, iters=ITERS).preds[-1],
                          port(left, right, iters=ITERS)[-1])

    class Silent(D.ToyRAFTShaped):  # returns zeros: nothing to measure the sign on
        def output(self, flow_up):
            return torch.zeros_like(flow_up)

    silent = build(Silent)
    with pytest.raises(ValueError, match="cannot tell the sign.*pass output_sign"):
        wrap(silent)(left, right, iters=ITERS)
    assert wrap(silent, output_sign=-1)(left, right, iters=ITERS).preds[-1].abs().max() == 0


def test_predict_measures_the_sign_of_a_positive_port():
    from stepreg.engine import predict

    port = build(D.PositivePort).eval()
    left, right = D.images(4)
    with torch.no_grad():
        _, final = port(left, right, iters=ITERS, test_mode=True)
    torch.testing.assert_close(predict(port, left, right, iters=ITERS), final)


def test_predict_calls_the_model_as_its_record_says_at_every_width():
    """``call=`` is a fact of the record: predict and predict_edge call the model through it (an
    OpenStereo-style ``forward(data: dict)`` model), also when ``width=`` resizes the pair first."""
    from stepreg.adapters import dict_call, facts_of
    from stepreg.engine import predict

    model = build(D.DictInDictOut).eval()
    left, right = D.images(4)
    call = dict_call()
    with torch.no_grad():
        own = model({"left": left, "right": right})["disp_preds"][-1]
    torch.testing.assert_close(predict(model, left, right, iters=3, call=call), -own[:, :1])
    assert facts_of(model, call=call).call is call
    half = predict(model, left, right, iters=3, call=call, width=left.shape[-1] // 2)
    assert half.shape == own[:, :1].shape and bool(torch.isfinite(half).all())
    with pytest.raises(ValueError, match="pass call="):
        predict(model, left, right, iters=3)
    empty = predict(model, left[..., :0, :], right[..., :0, :], iters=3, call=call)
    assert empty.shape == (left.shape[0], 1, 0, left.shape[-1])


def test_predict_measures_the_sign_of_a_raft_shaped_model_on_positive_disparity():
    from stepreg.engine import predict

    model = build(D.DEFOMShaped).eval()
    left, right = D.images(4)
    with torch.no_grad():
        final = model(left, right, iters=ITERS, test_mode=True)
    assert float(final.mean()) > 0
    torch.testing.assert_close(predict(model, left, right, iters=ITERS), final)


def test_a_model_of_no_known_structure_is_refused_naming_kind():
    class Unknown(nn.Module):
        def __init__(self):
            super().__init__()
            self.refiner = nn.Conv2d(1, 1, 1)

    with pytest.raises(ValueError, match=r"Unknown has no submodule named like an update block.*update_blocks="):
        wrap(Unknown())
    with pytest.raises(ValueError, match="update_blocks"):
        wrap(Unknown(), kind="raft_stereo")

    class Unreadable(D.ToyRAFTShaped):  # an update block, but no probe pass runs: nothing measured
        def forward(self, left, right, iters=4, test_mode=False):
            if left.shape[-1] > D.W:
                raise RuntimeError("this model only takes 64-pixel-wide images")
            return super().forward(left, right, iters, test_mode)

    with pytest.raises(ValueError, match=r"cannot tell whether Unreadable's update blocks iterate on disparity.*"
                                         r"probe forward pass failed \(RuntimeError: this model only.*"
                                         r"pass estimate_sign=\+1 \(disparity\) or -1"):
        wrap(Unreadable())
    with pytest.raises(ValueError, match=r"A family name is no evidence of a sign: pass estimate_sign="):
        wrap(Unreadable(), kind="raft_stereo")  # a family's name does not give the sign
    model = Unreadable()
    out = wrap(model, estimate_sign=-1)(*D.images(), iters=3)  # given; the relations measured on this pass
    assert len(out.preds) == 3 and out.prevs[0].shape[-1] == D.W // D.FACTOR
    assert wrap(model).facts.source["estimate_sign"] == "given" and wrap(model).facts.relations == {
        "update_block": "add"}


def test_stepwise_loss_and_metrics_take_the_adapters_output():
    model = build(D.TupleIGEVDescendant).train()
    left, right = D.images(5)
    out = wrap(model)(left, right, iters=ITERS)
    gt = torch.rand(2, 1, D.H, D.W) * 10 + 2
    valid = gt < 11
    cfg = stepreg.StepwiseConfig.paper("igev_stereo")
    a = stepreg.stepwise_loss(out, gt, valid, config=cfg, return_terms=True)
    b = stepreg.stepwise_loss(out.preds, gt, valid, init=out.init, prevs=out.prevs, deltas=out.deltas, config=cfg, return_terms=True)
    assert torch.equal(a.total, b.total) and a.init > 0  # the init term is there
    with pytest.raises(ValueError, match="StepwiseOutput alone"):
        stepreg.stepwise_loss(out, gt, valid, init=out.init, config=cfg, return_terms=True)
    assert torch.equal(stepreg.sequence_loss(out, gt, valid), stepreg.sequence_loss(out.preds, gt, valid))
    # what upstream's sequence_loss logs: epe and the fractions within 1/3/5 px of the last prediction
    m = stepreg.training_metrics(out, gt, valid, max_disp=192)
    epe = (out.preds[-1] - gt).abs()[valid]
    assert all(v.dim() == 0 and not v.requires_grad for v in m.values())  # no host sync: tensors
    assert float(m["epe"]) == pytest.approx(float(epe.detach().mean()), rel=1e-5)
    for t in (1, 3, 5):
        assert float(m[f"{t}px"]) == pytest.approx(float((epe.detach() < t).float().mean()), rel=1e-5)


def test_compiled_model_records_and_range_controls_every_update():
    model = build(D.TwoBlockDescendant)
    compiled = torch.compile(model, backend="eager")
    left, right = D.images(6)
    eager = wrap(model)(left, right, iters=ITERS)
    out = wrap(compiled)(left, right, iters=ITERS)
    assert len(out.deltas) == ITERS and torch.allclose(out.preds[-1], eager.preds[-1], atol=1e-6)
    handle = attach_sru(compiled, m=0.01)
    assert "_orig_mod.sru.conv3.weight" in compiled.state_dict()
    bounded = wrap(compiled)(left, right, iters=ITERS)
    assert all(d.abs().max() <= 0.015 + 1e-6 for d in bounded.deltas)
    handle.remove()


def test_load_checkpoint_into_a_dataparallel_model(tmp_path):
    src = build(D.TwoBlockDescendant, seed=1)
    path = tmp_path / "ckpt.pth"
    torch.save(nn.DataParallel(src).state_dict(), path)  # saved as upstream does: module.* keys
    dst = nn.DataParallel(build(D.TwoBlockDescendant, seed=2))
    load_checkpoint(dst, path)
    assert all(torch.equal(a, b) for a, b in zip(src.state_dict().values(), dst.module.state_dict().values()))


# --------------------------------------------------------------------------- DDP, gloo, 2 processes
def _ddp_worker(rank: int, world: int, port: int, cls_name: str, results) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        model = build(getattr(D, cls_name)).train()
        try:  # DDP fixes its parameters when built: an SRU attached to it would train apart on each rank
            attach_sru(nn.parallel.DistributedDataParallel(model, find_unused_parameters=True), m=0.01)
            refused = ""
        except ValueError as exc:
            refused = str(exc)
        handle = attach_sru(model, m=0.01)  # the fix the message names
        ddp = nn.parallel.DistributedDataParallel(model, find_unused_parameters=True)
        keys = [k for k in ddp.state_dict() if ".sru." in k]
        left, right = D.images(7)
        out = wrap(ddp)(left[rank:rank + 1], right[rank:rank + 1], iters=ITERS)
        loss = stepreg.stepwise_loss(out, torch.full((1, 1, D.H, D.W), 3.0),
                                     config=stepreg.StepwiseConfig.paper(spec_for(model).name, m=0.01), return_terms=True)
        loss.total.backward()
        grad = torch.cat([p.grad.flatten() for p in model.sru.parameters()])
        results[rank] = (len(out.deltas), max(float(d.abs().max()) for d in out.deltas), keys, grad, refused)
        handle.remove()
    finally:
        dist.destroy_process_group()


@pytest.mark.parametrize("cls", [D.TwoBlockDescendant, D.TupleIGEVDescendant], ids=lambda c: c.__name__)
def test_ddp_two_processes_record_every_update_and_share_sru_gradients(cls):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    results = mp.Manager().dict()
    mp.spawn(_ddp_worker, args=(2, port, cls.__name__, results), nprocs=2, join=True)
    for rank in (0, 1):
        n, bound, keys, _, refused = results[rank]
        assert n == ITERS and bound <= 0.015 + 1e-6 and "module.sru.conv3.weight" in keys
        assert "attach it to the model first, then wrap it" in refused
    torch.testing.assert_close(results[0][3], results[1][3])  # DDP averaged the SRU's gradients


def test_the_recorder_alone_under_dataparallel_threads_says_to_use_wrap():
    from stepreg.hooks import UpdateRecorder

    model = build(D.TwoBlockDescendant)
    net = D.ThreadedDataParallel(model)
    left, right = D.images(8)
    rec = UpdateRecorder.for_model(net, negate=True)
    assert len(rec.blocks) == 2  # both update blocks, through the wrapper
    with rec:
        net(left, right, iters=ITERS)
    with pytest.raises(RuntimeError, match="use stepreg.adapters.wrap"):
        rec.prevs
    with rec:  # in the caller's thread it records as always
        model(left, right, iters=ITERS)
    assert len(rec.prevs) == ITERS


def test_a_block_whose_output_is_no_known_update_gives_the_effective_one():
    """ScaleFactorDescendant's scale_update returns s with estimate * (1 + s): neither an
    update, a factor nor a new estimate. Its update is the difference of consecutive
    estimates; the SRU leaves it alone and says so; partial coverage is still refused."""
    model = build(D.ScaleFactorDescendant).train()
    left, right = D.images(9)
    wrapped = wrap(model)
    assert wrapped.facts.relations == {"update_block": "add", "scale_update": "effective"}
    out = wrapped(left, right, iters=ITERS)
    for k in range(ITERS - 1):  # exactly the next estimate, at every update
        torch.testing.assert_close(out.prevs[k + 1], out.prevs[k] + out.deltas[k], atol=1e-5, rtol=0)
    assert out.deltas[1].requires_grad  # the gradient of what the block returned, straight through
    with pytest.raises(ValueError, match=r"cannot range-control the update block\(s\) \['scale_update'\].*"
                                         r"uncontrolled=\['scale_update'\]"):
        attach_sru(model, m=0.01)  # a range control that would leave a block that runs unbounded
    with pytest.warns(UserWarning, match=r"leaves ScaleFactorDescendant's update block\(s\) \['scale_update'\]"):
        handle = attach_sru(model, m=0.01, uncontrolled=["scale_update"])  # partial control, asked for
    assert handle.uncontrolled == ["scale_update"]
    controlled = wrap(model)(left, right, iters=ITERS)
    assert all(float(controlled.deltas[k].detach().abs().max()) <= 0.015 + 1e-6 for k in (0, 2, 3))
    handle.remove()
    out = wrap(model, update_blocks=["update_block"])  # without the scale block: refused as partial
    with pytest.raises(ValueError, match=r"recorded 4 update\(s\)"):
        out(left, right, iters=ITERS)


def test_resolution_factor_is_measured_when_the_config_cannot_tell():
    torch.manual_seed(0)
    model = D.ToolkitConfigRAFT().train()
    left, right = D.images()
    out = wrap(model, kind="raft_stereo")(left, right, iters=3)
    assert out.factor == D.FACTOR
    gt = torch.full((2, 1, D.H, D.W), 3.0)
    assert torch.isfinite(stepreg.stepwise_loss(out, gt, config=stepreg.StepwiseConfig.paper("raft_stereo")))


def test_a_config_that_contradicts_the_shapes_is_refused_naming_both():
    model = D.WrongDownsampleRAFT().train()
    left, right = D.images()
    with pytest.raises(ValueError, match=r"config says its updates run at 1/2 \(n_downsample\), but its update "
                                         r"blocks read estimates at 1/4"):
        wrap(model)


def test_an_init_at_the_update_resolution_is_upsampled_in_full_resolution_pixels():
    torch.manual_seed(0)
    model = D.LowResInitIGEV().train()
    left, right = D.images()
    out = wrap(model, kind="igev_stereo")(left, right, iters=2)
    low = model._init_low
    assert out.init.shape == out.preds[0].shape == (2, 1, D.H, D.W)
    expected = F.interpolate(low, size=(D.H, D.W), mode="bilinear", align_corners=False) * D.FACTOR
    torch.testing.assert_close(out.init, expected)
    gt = torch.full((2, 1, D.H, D.W), 16.0)
    loss = stepreg.stepwise_loss(out, gt, config=stepreg.StepwiseConfig.paper("igev_stereo"), return_terms=True)
    assert float(loss.init.detach()) > 0
    loss.total.backward()


def test_dict_outputs_are_read_and_their_coverage_checked():
    torch.manual_seed(0)
    model = D.DictOutputTwoBlock().train()
    left, right = D.images()
    out = wrap(model)(left, right, iters=4)
    raw = model(left, right, iters=4)
    assert len(out.preds) == 4 and torch.equal(out.preds[-1], -raw["disp_preds"][-1])
    with pytest.raises(ValueError, match=r"made 2 update\(s\) on the probe's pass, but DictOutputTwoBlock returned "
                                         r"lists of \[4\] predictions.*update_blocks="):
        attach_sru(model, update_blocks=["update_block"])  # misses update_block_late: refused before it runs


@pytest.mark.parametrize("iters", [3, 4])
def test_the_per_update_list_is_the_one_that_follows_the_updates(iters):
    """IGEV++'s ([agg0, agg1, agg2], preds): at iters=3 both lists have three entries; the
    predictions are the list that matches the recorded estimates, whatever its position."""
    torch.manual_seed(0)
    model = D.MultiRangeIGEV().train()
    left, right = D.images()
    out = wrap(model, kind="igev_stereo")(left, right, iters=iters)
    aggs, preds = model(left, right, iters=iters)
    assert len(out.preds) == iters
    for a, b in zip(out.preds, preds):
        torch.testing.assert_close(a, b)


def test_openstereo_forward_dict_convention_through_dict_call():
    from stepreg.adapters import dict_call

    torch.manual_seed(0)
    model = D.DictInDictOut(iters=3).train()
    left, right = D.images()
    with pytest.raises(ValueError, match=r"probe forward pass failed \(TypeError.*pass call= \(stepreg.adapters.dict_call"):
        wrap(model)  # the plain call does not fit its forward
    net = wrap(model, call=dict_call())
    out = net(left, right, iters=3)
    assert len(out.preds) == len(out.deltas) == 3
    raw = model({"left": left, "right": right})["disp_preds"]
    assert torch.equal(out.preds[-1], -raw[-1])
    with pytest.raises(TypeError, match="call must be a callable"):
        wrap(model, call="dict")


def test_an_sru_of_the_wrong_width_names_the_arguments_that_fix_it():
    torch.manual_seed(0)
    model = D.TupleIGEVDescendant().train()
    left, right = D.images()
    with pytest.raises(ValueError, match=r"feature_channels=5 for 'update_block' contradicts the width measured on "
                                         r"TupleIGEVDescendant \(9\)"):
        attach_sru(model, feature_channels=5)  # the block reads 2 * RADIUS + 1 = 9 channels
    assert not hasattr(model, "sru")


# --------------------------------------------------------------------------- facts measured on the model
def _own(model, left, right, iters):
    """The model's own positive-disparity predictions (the stand-ins' outputs by construction)."""
    out = model(left, right, iters=iters)
    preds = out["disp_preds"] if isinstance(out, dict) else out[1] if isinstance(out, tuple) else out
    return preds


def test_a_raft_shaped_model_on_positive_disparity_is_measured_not_guessed():
    """DEFOM-Stereo's case: RAFT-Stereo's module names, positive disparity, a scale update.
    Its sign is measured through its lookups (not taken from the names), its scale update is
    read as (s - 1) * estimate, and the loss is the loss of its true outputs."""
    model = build(D.DEFOMShaped).train()
    left, right = D.images(3)
    wrapped = wrap(model)
    assert spec_for(model).name == "raft_stereo"  # what its names suggest
    assert wrapped.facts.estimate_sign == 1 and wrapped.spec.name == "igev_stereo"  # what it is
    assert wrapped.facts.relations == {"update_block": "add", "scale_update_block": "mul"}
    assert "structure suggested raft_stereo" in wrapped.facts.family_how
    with torch.no_grad():
        own = _own(model, left, right, ITERS)
        out = wrapped(left, right, iters=ITERS)
    for a, b in zip(out.preds, own):
        torch.testing.assert_close(a, b)  # +disparity, as the model returns it
    for k in range(ITERS - 1):
        torch.testing.assert_close(out.prevs[k + 1], out.prevs[k] + out.deltas[k], atol=1e-5, rtol=1e-5)
    assert float(out.prevs[0].min()) > 0
    with pytest.raises(ValueError, match=r"kind='raft_stereo' iterates on flow = -disparity, but DEFOMShaped's "
                                         r"update blocks iterate on disparity.*pass kind= one of \['igev_stereo'\]"):
        wrap(model, kind="raft_stereo")
    with pytest.raises(ValueError, match=r"output_sign=-1 \(given\) contradicts DEFOMShaped's output_sign, which was "
                                         r"measured as 1"):
        wrap(model, output_sign=-1)


@pytest.mark.parametrize("dict_output", [False, True], ids=["tuple", "dict"])
def test_monster_shaped_trains_with_wrap_and_attach_sru_on_its_defaults(dict_output):
    """Three kinds of update blocks of two feature widths (one SRU per width), a monocular
    estimate continued by its own block, predictions interleaved, a refinement added to the
    last one; a dict output too. Every update is read and range-controlled."""
    model = build(lambda: D.MonSterShaped(dict_output=dict_output)).train()
    left, right = D.images(4)
    gt = torch.full((2, 1, D.H, D.W), 6.0)
    handle = attach_sru(model, m=0.5)
    assert sorted(model.sru.keys()) == ["w8", "w9"] and handle.uncontrolled == []
    wrapped = wrap(model)
    assert wrapped.spec.name == "igev_stereo" and set(wrapped.facts.relations.values()) == {"add"}
    iters = 6
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    sru_before = {k: v.clone() for k, v in model.sru.state_dict().items() if v.is_floating_point()}
    for _ in range(2):
        out = wrapped(left, right, iters=iters)
        assert len(out.preds) == len(out.deltas) == iters + 3  # 3 monocular predictions interleaved
        assert all(float(d.detach().abs().max()) <= 1.5 * 0.5 + 1e-5 for d in out.deltas)
        loss = stepreg.stepwise_loss(out, gt, config=stepreg.StepwiseConfig.paper("igev_stereo", m=0.5))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    changed = [k for k, v in model.sru.state_dict().items() if k in sru_before and not torch.equal(v, sru_before[k])]
    assert any(k.startswith("w8.") for k in changed) and any(k.startswith("w9.") for k in changed)
    handle.remove()
    with pytest.raises(ValueError, match=r"the hooked update block\(s\) \['update_block'\] made 1 update\(s\) on "
                                         r"the probe's pass, but MonSterShaped returned lists of \[7\] predictions"):
        attach_sru(model, update_blocks=["update_block"])  # refused before it runs


def test_an_appended_refinement_prediction_is_handled_and_an_unhooked_update_is_not(monkeypatch):
    """DLNR: one prediction more than updates, at the end: every prediction keeps its
    full-resolution terms, the refinement gets its effective update as its record. The same
    count from an update no hook saw (at the start) is refused."""
    model = build(lambda: D.RefiningRAFT(refine="always")).train()
    left, right = D.images(5)
    handle = attach_sru(model)
    out = wrap(model)(left, right, iters=4)
    assert len(out.preds) == 5 and len(out.prevs) == len(out.deltas) == 5
    assert out.deltas[-1].requires_grad
    torch.testing.assert_close(out.prevs[4], out.prevs[3] + out.deltas[3].detach(), atol=1e-6, rtol=0)
    facts = wrap(model).facts
    assert facts.appended is True and facts.source["appended"] == "measured"
    calls = []  # measured once, kept in the record: later passes (wrap and the SRU's check) read no value back

    def counted(*args):
        calls.append(1)
        return True

    monkeypatch.setattr(stepreg.adapters.facts, "appended_last", counted)
    monkeypatch.setattr(stepreg.hooks, "appended_last", counted)
    for _ in range(2):
        assert len(wrap(model)(left, right, iters=4).preds) == 5
    assert calls == []
    monkeypatch.undo()
    model.refine = "never"
    assert len(wrap(model)(left, right, iters=4).preds) == 4
    handle.remove()
    mixer = build(D.MixerDescendant).train()
    with pytest.raises(ValueError, match=r"recorded 4 update\(s\)"):
        wrap(mixer)(left, right, iters=5)
    sru = attach_sru(mixer)
    with pytest.raises(ValueError, match=r"the SRU saw 4 update\(s\)"):
        mixer(left, right, iters=5)
    sru.remove()


def test_igev_plus_plus_names_are_read_as_the_igev_family():
    """cost_agg0/1/2 and no cost_agg: RAFT-Stereo's structure by names; measured positive
    disparity from an init: IGEV-Stereo's family (m = 2), the per-update list chosen."""
    model = build(D.IGEVPlusPlusShaped).train()
    left, right = D.images(6)
    wrapped = wrap(model)
    assert wrapped.spec.name == "igev_stereo"
    handle = attach_sru(model)
    assert model.sru.m == stepreg.StepwiseConfig.paper("igev_stereo").m
    with torch.no_grad():
        out = wrapped(left, right, iters=4)
        own = model(left, right, iters=4)[1]
    for a, b in zip(out.preds, own):
        torch.testing.assert_close(a, b)
    handle.remove()


@pytest.mark.parametrize("cls", [D.TwoBlockDescendant, D.PositivePort, D.TupleIGEVDescendant, D.DEFOMShaped,
                                 D.MonSterShaped, D.RefiningRAFT, D.IGEVPlusPlusShaped], ids=lambda c: c.__name__)
def test_the_probe_leaves_the_model_as_it_was(cls):
    """The measurement runs without gradients and puts back buffers and the RNG: the
    model's outputs after wrap() are bit for bit the outputs before."""
    model = build(cls).train()
    model.bn = nn.BatchNorm2d(3)  # a buffer the probe's passes would move
    left, right = D.images(7)
    torch.manual_seed(5)
    before = _own(model, left, right, 4)
    stats = model.bn.running_mean.clone()
    torch.manual_seed(5)
    wrap(model)
    after = _own(model, left, right, 4)
    assert all(torch.equal(a, b) for a, b in zip(before, after)) and torch.equal(stats, model.bn.running_mean)


def test_the_criterion_takes_its_default_config_from_the_measured_family():
    from stepreg.adapters import stepwise_criterion

    criterion = stepwise_criterion(build(D.DEFOMShaped).train())  # RAFT-Stereo's names, IGEV-Stereo's sign
    assert criterion.wrapper.spec.name == "igev_stereo"
    assert criterion.config.m == stepreg.StepwiseConfig.paper("igev_stereo").m


def test_defom_shaped_trains_with_wrap_and_attach_sru_on_its_defaults():
    """Two widths (9, 15): one SRU each; the scale update range-controlled through its
    additive equivalent (s - 1) * estimate, and still a scale."""
    model = build(D.DEFOMShaped).train()
    left, right = D.images(8)
    handle = attach_sru(model, m=0.25)
    assert sorted(model.sru.keys()) == ["w15", "w9"] and handle.uncontrolled == []
    wrapped = wrap(model)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    gt = torch.full((2, 1, D.H, D.W), 20.0)
    for _ in range(2):
        out = wrapped(left, right, iters=ITERS)
        assert len(out.deltas) == ITERS
        assert all(float(d.detach().abs().max()) <= 1.5 * 0.25 + 1e-4 for d in out.deltas)
        for k in range(ITERS - 1):  # the model's own estimates, scale updates included
            torch.testing.assert_close(out.prevs[k + 1], out.prevs[k] + out.deltas[k].detach(), atol=1e-4, rtol=1e-4)
        loss = stepreg.stepwise_loss(out, gt, config=stepreg.StepwiseConfig.paper("igev_stereo", m=0.25))
        optimizer.zero_grad()
        loss.backward()
        assert model.sru["w15"].conv3.weight.grad is not None and model.sru["w9"].conv3.weight.grad is not None
        optimizer.step()
    handle.remove()


# --------------------------------------------------------------------------- one record of facts (issue 27)
def test_records_that_are_not_the_estimate_are_refused_before_training():
    """A block that updates a set of candidates (its records chain, but the model predicts another
    estimate) and one that returns a cost update (the last update cannot be measured): refused at
    wrap() and attach_sru(), naming the measured cause and the reader."""
    left, right = D.images(11)
    candidates = build(D.CandidateSetRAFT).train()
    for make in (lambda m: wrap(m), lambda m: attach_sru(m, m=1.0), lambda m: stepreg.adapters.stepwise_criterion(m)):
        with pytest.raises(ValueError, match=r"CandidateSetRAFT's prediction 0 is not an upsampling of the estimate "
                                             r"after the update recorded in 'update_block'.*reader=UpdateReader"):
            make(candidates)
    assert not hasattr(candidates, "sru")
    cost = build(D.CostUpdateRAFT).train()
    for make in (lambda m: wrap(m, estimate_sign=-1), lambda m: attach_sru(m, m=1.0)):
        with pytest.raises(ValueError, match=r"the last update of CostUpdateRAFT's block 'update_block' .* cannot be "
                                             r"measured.*reader=UpdateReader"):
            make(cost)
    with torch.no_grad():
        assert len(candidates(left, right, iters=3)) == 3  # the models themselves are left as they were


def test_predictions_refined_after_every_update_are_refused_unless_said():
    model = build(D.RefineEveryRAFT).train()
    left, right = D.images(12)
    with pytest.raises(ValueError, match=r"RefineEveryRAFT's prediction 0 is not an upsampling.*refined=True"):
        wrap(model)
    out = wrap(model, refined=True)(left, right, iters=ITERS)
    with torch.no_grad():
        own = model(left, right, iters=ITERS)
    for a, b in zip(out.preds, own):
        torch.testing.assert_close(a, -b)  # the model's own (refined) predictions, positive
    for k in range(ITERS - 1):
        torch.testing.assert_close(out.prevs[k + 1], out.prevs[k] + out.deltas[k], atol=1e-5, rtol=0)


def test_a_cascade_is_held_to_one_unit_of_length():
    """One block at 1/16, 1/8 and 1/4: the records are expressed at 1/4 in its pixels, and the SRU
    holds every stage to 1.5 m of those pixels (without the stage scale, a 1/16 update of 1.5 m
    would be 6 m at 1/4)."""
    model = build(lambda: D.CascadeRAFT(gain=50.0)).train()
    left, right = (255 * torch.rand(2, 3, 64, 128, generator=torch.Generator().manual_seed(s)) for s in (1, 2))
    wrapped = wrap(model)
    assert wrapped.facts.factors == {"update_block": (4, 8, 16)} and wrapped.facts.finest == 4
    out = wrapped(left, right, iters=6)
    assert out.factor == 4 and all(p.shape[-2:] == (16, 32) for p in out.prevs)
    assert max(float(d.detach().abs().max()) for d in out.deltas[:2]) > 6.0  # stressed: far beyond the bound
    handle = attach_sru(model, m=1.0)
    controlled = wrapped(left, right, iters=6)
    assert all(float(d.detach().abs().max()) <= 1.5 + 1e-4 for d in controlled.deltas)
    with torch.no_grad():
        own = model(left, right, iters=6)
    for a, b in zip(controlled.preds, own):  # the records follow the controlled model's own predictions
        torch.testing.assert_close(a, -b)
    handle.remove()


@pytest.mark.parametrize("seed", range(4))
def test_the_probe_neither_depends_on_nor_moves_pythons_or_numpys_generators(seed):
    import random

    import numpy as np

    from stepreg.adapters import facts_of

    model = build(D.RandomJitterRAFT).train()
    random.seed(seed)
    np.random.seed(seed)
    facts = facts_of(model)
    drawn = (random.random(), float(np.random.rand()))
    random.seed(seed)
    np.random.seed(seed)
    assert drawn == (random.random(), float(np.random.rand()))
    assert facts.estimate_sign == -1 and facts.source["estimate_sign"] == "measured"


def test_an_unmeasurable_sign_needs_its_argument_not_a_family_name():
    model = build(D.BlindLookupRAFT).train()
    left, right = D.images(13)
    for kind in (None, "raft_stereo", "igev_stereo"):
        with pytest.raises(ValueError, match=r"cannot tell whether BlindLookupRAFT's update blocks iterate.*"
                                             r"neither direction.*pass estimate_sign=\+1 \(disparity\) or -1"):
            wrap(model, kind=kind)
    with pytest.raises(ValueError, match="estimate_sign="):
        attach_sru(build(D.BlindLookupRAFT), kind="igev_stereo")
    out = wrap(model, estimate_sign=-1)(left, right, iters=ITERS)  # given: the record says so
    with torch.no_grad():
        own = model(left, right, iters=ITERS)
    torch.testing.assert_close(out.preds[-1], -own[-1])
    with pytest.raises(ValueError, match=r"estimate_sign=1 \(given\) contradicts BlindLookupRAFT's estimate_sign, "
                                         r"which was given as -1"):
        wrap(model, estimate_sign=1)
    with pytest.raises(ValueError, match=r"kind='igev_stereo' iterates on disparity, but BlindLookupRAFT's update "
                                         r"blocks iterate on flow = -disparity \(given"):
        wrap(model, kind="igev_stereo")


def test_every_consumer_reads_the_one_record():
    from stepreg.adapters import facts_of, feature_channels, stepwise_criterion
    from stepreg.engine import predict

    model = build(D.BlindLookupRAFT).train()
    facts = facts_of(model, estimate_sign=-1, feature_channels=9)
    wrapped = wrap(model)
    handle = attach_sru(model, m=1.0)
    criterion = stepwise_criterion(model)
    assert wrapped.facts is facts and handle.facts is facts and criterion.facts is facts
    assert facts_of(nn.DataParallel(model)) is facts and feature_channels(model) == 9
    left, right = D.images(14)
    criterion.remove()
    handle.remove()
    model.eval()
    with torch.no_grad():
        predict(model, left, right, iters=3)  # no estimate_sign here: the record has it
    assert facts.source["output_sign"] == "measured" and facts.output_sign == -1
    other = build(D.BlindLookupRAFT).eval()
    with pytest.raises(ValueError, match="estimate_sign="):
        predict(other, left, right, iters=3)  # another model: another record, nothing known


def test_every_entry_point_takes_the_same_fact_arguments():
    """stepwise_criterion takes call= (its refusals name it), engine.predict the sign arguments; and
    predict reads the family and sign of the record wrap reads (IGEV++- and DEFOM-shaped)."""
    import inspect

    from stepreg.adapters import dict_call, facts_of, stepwise_criterion
    from stepreg.engine import predict

    for fn in (wrap, attach_sru):
        params = set(inspect.signature(fn).parameters) | set(inspect.signature(stepreg.adapters.wrapper.StepwiseWrapper).parameters)
        assert {"kind", "call", "reader", "update_blocks", "estimate_sign", "output_sign", "feature_channels",
                "refined"} <= params
    model = D.DictInDictOut(iters=3).train()
    criterion = stepwise_criterion(model, call=dict_call())
    left, right = D.images(15)
    preds = model({"left": left, "right": right})["disp_preds"]
    loss, _ = criterion(preds, -torch.full((2, 1, D.H, D.W), 4.0), torch.ones(2, D.H, D.W))
    assert torch.isfinite(loss)
    criterion.remove()
    for cls in (D.IGEVPlusPlusShaped, D.DEFOMShaped):
        model = build(cls).eval()
        with torch.no_grad():
            disp = predict(model, left, right, iters=3)
        facts = facts_of(model)
        assert facts.spec.name == "igev_stereo" and facts.output_sign == 1 and float(disp.mean()) > 0
        assert wrap(model.train()).facts is facts
    port = build(D.BlindLookupRAFT).eval()
    with torch.no_grad():
        assert predict(port, left, right, iters=3, estimate_sign=-1).shape == (2, 1, D.H, D.W)
