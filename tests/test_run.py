"""stepreg.engine's training configuration and run plumbing: TrainConfig, fit over it,
the one progress reporter, the stop flag, resume rules, the scheduler fast-forward,
the training sets of a run (CPU, tiny models)."""
from __future__ import annotations

import argparse
import dataclasses
import json
import signal

import pytest
import torch

import stepreg
from stepreg import engine as T
from stepreg.engine.fit import LossLog
from stepreg.cli import common
from stepreg.engine.run import fast_forward

torch.set_num_threads(1)

OBJ = stepreg.StepwiseConfig.paper("raft_stereo")


def _result(total: float, lr: float = 1e-3, skipped: bool = False) -> T.step.StepResult:
    parts = {"total": total, "init": 0.0, "clip": total / 2, "full": total / 2, "edge": 0.0, "estimator": 0.0}
    return T.step.StepResult(parts, 1.0, lr, skipped)


def test_train_config_checks_types_and_values_naming_the_field():
    cfg = T.TrainConfig(OBJ, steps=4, batch_size=2, iters=2)
    assert (cfg.lr, cfg.warmup, cfg.extra_steps, cfg.amp, cfg.estimator_loss) == (2e-4, 0.01, 100, "off", "authors")
    assert dataclasses.replace(cfg, steps=8).steps == 8
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.steps = 3
    with pytest.raises(TypeError, match="objective must be a StepwiseConfig"):
        T.TrainConfig("ros_dcb", 4, 2, 2)
    for field, value, error, match in (("steps", 0, ValueError, "steps must be >= 1"),
                                       ("batch_size", 2.0, TypeError, "batch_size must be an int"),
                                       ("lr", 0.0, ValueError, "lr must be > 0"),
                                       ("warmup", 1.0, ValueError, "warmup must be < 1"),
                                       ("amp", "fp8", ValueError, "amp must be one of"),
                                       ("skip_nonfinite", 1, TypeError, "skip_nonfinite must be a bool"),
                                       ("estimator_loss", "bce", ValueError, "estimator_loss must be one of"),
                                       ("num_workers", -1, ValueError, "num_workers must be >= 0")):
        with pytest.raises(error, match=match):
            dataclasses.replace(cfg, **{field: value})
    T.TrainConfig(OBJ, 4, 2, 2, estimator_loss=lambda *a, **k: torch.zeros(()))  # a callable is fine


def test_fit_takes_a_train_config_and_equals_train_steps_by_hand():
    data = T.data.TrainingSet(T.build_dataset("synthetic", size=(32, 64), num_samples=8, seed=0), seed=0)
    cfg = T.TrainConfig(OBJ, steps=3, batch_size=2, iters=2, lr=1e-3, seed=5)
    states = []
    for by_hand in (False, True):
        T.state.seed_everything(0)
        net, _ = T.models.prepare_model("raft_stereo", "tiny", "ros_dcb")
        module = T.TrainingModule(net).train()
        T.recipe.freeze_bn(module)
        if by_hand:
            opt, sched = T.recipe.build_optimizer(module.parameters(), cfg.lr, cfg.steps)
            sampler = T.data.StepBatchSampler(len(data), 2, seed=5, num_steps=3)
            for keys in sampler:
                batch = torch.utils.data.default_collate([data[k] for k in keys])
                T.train_step(module, batch, cfg, optimizer=opt, scheduler=sched, scaler=T.recipe.make_scaler("cpu"))
        else:
            log = LossLog(2)
            done = T.fit(module, data, cfg, hooks=[log])
            assert (done.step, done.stopped) == (3, False) and [r["step"] for r in log.rows] == [2]
        states.append(net.state_dict())
    for k in states[0]:
        assert torch.equal(states[0][k], states[1][k]), k
    with pytest.raises(TypeError, match="cfg must be a TrainConfig"):
        T.fit(module, data, {"steps": 3})
    with pytest.raises(ValueError, match="both optimizer and scheduler"):
        T.fit(module, data, cfg, optimizer=opt)


def test_progress_lines_windows_and_log(tmp_path, capsys):
    report = T.progress.Progress(6, start=1, every=2, label="arm", folder=tmp_path)
    for step in range(2, 7):
        report(step, _result(float(step), skipped=step == 3))
    report.line("a line")
    report.close()
    lines = capsys.readouterr().out.splitlines()
    assert [line.split(" | ")[0] for line in lines[:3]] == ["  [arm] step       2/6", "  [arm] step       4/6",
                                                           "  [arm] step       6/6"]
    assert "loss 2.0000 (init 0.0000 clip 1.0000 full 1.0000 edge 0.0000) | lr 1.00e-03" in lines[0]
    assert "loss 3.5000" in lines[1] and lines[1].endswith("| skipped 1") and lines[3] == "a line"
    rows = [json.loads(x) for x in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [2, 4, 6] and rows[1]["loss/total"] == 3.5 and rows[1]["loss/skipped"] == 0.5
    quiet = T.progress.Progress(4, every=0, enabled=True)
    quiet(4, _result(1.0))
    assert capsys.readouterr().out == ""
    with pytest.raises(ValueError, match="show must be"):
        T.progress.Progress(4, show="tqdm")


def test_stop_flag_sets_on_a_signal_and_names_its_exit_status():
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        flag = T.run.StopFlag().install()
        assert not flag()
        signal.raise_signal(signal.SIGTERM)
        assert flag() and flag.exit_status == 143
        flag.signum = signal.SIGINT
        assert flag.exit_status == 130
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)


def test_resume_rules_take_saved_settings_and_refuse_other_runs(tmp_path):
    parser = argparse.ArgumentParser()
    parser.add_argument("--lr", type=float, default=1.0)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--out", default="x")
    rules = T.run.ResumeRules(may_change=("steps",), ignored=("out",), defaults={"lr": 1.0}, command="prog --resume")
    args, given = T.run.ResumeRules.parse_args(parser, ["--steps", "20", "--out", "y"])
    assert given == {"steps", "out"}
    rules.apply(args, given, {"lr": 3.0, "steps": 10, "out": "z"}, parser)
    assert (args.lr, args.steps, args.out) == (3.0, 20, "y")
    args, given = T.run.ResumeRules.parse_args(parser, ["--lr", "2"])
    with pytest.raises(ValueError, match=r"lr: checkpoint 3.0, now 2.0\. .*\(prog --resume\)"):
        rules.apply(args, given, {"lr": 3.0}, parser)
    with pytest.raises(ValueError, match="is not a valid --steps"):
        rules.apply(parser.parse_args([]), set(), {"steps": "ten"}, parser)
    with pytest.raises(T.outputs.UserError, match="holds no checkpoint.pt and no config.json"):
        rules.read(tmp_path, args, given, parser)
    (tmp_path / "config.json").write_text(json.dumps({"lr": 5.0}))
    args, given = T.run.ResumeRules.parse_args(parser, [])
    assert rules.read(tmp_path, args, given, parser) is None and args.lr == 5.0


def test_fast_forward_puts_a_scheduler_at_a_step_of_its_plan():
    def fresh():
        return T.recipe.build_optimizer([torch.nn.Parameter(torch.zeros(1))], 1e-3, 20, warmup=0.25)

    opt, sched = fresh()
    for _ in range(7):
        opt.step()
        sched.step()
    opt2, sched2 = fresh()
    fast_forward(sched2, 7)
    assert opt2.param_groups[0]["lr"] == pytest.approx(opt.param_groups[0]["lr"])


def test_training_sets_and_build_dataset_overrides():
    train, val = T.data.training_sets("synthetic", crop=(32, 64), seed=3, num_samples=6, val_samples=2, augment=False)
    assert isinstance(train, T.data.TrainingSet) and len(train) == 6 and len(val) == 2
    assert train[(0, 0)]["left"].shape == (3, 32, 64)
    assert T.data.training_sets("synthetic", crop=(32, 64), num_samples=4, val_samples=0)[1] is None
    wide = T.build_dataset("synthetic", size=(32, 64), num_samples=2, overrides={"scene_width": 300.0})
    assert wide.scene_width == 300.0
    with pytest.raises(ValueError, match="overrides are parameters of the synthetic sets"):
        T.build_dataset("kitti2015", "/nowhere", overrides={"scene_width": 1.0})
    with pytest.raises(ValueError, match="needs augmentation"):
        T.data.training_sets("kitti2015", "/nowhere", crop=(32, 64), augment=False, val_samples=0)


def test_require_names_the_flag_out_of_range(capsys):
    parser = argparse.ArgumentParser(prog="p")
    args = argparse.Namespace(steps=0, lr=1.0, warmup=None)
    with pytest.raises(SystemExit):
        common.require(parser, args, ge1=("steps",), positive=("lr",), fraction=("warmup",))
    assert "--steps must be >= 1, got 0" in capsys.readouterr().err
    common.require(parser, argparse.Namespace(lr=2.0, warmup=0.5), positive=("lr",), fraction=("warmup",))


def _training_run(out, steps: int = 4) -> T.run.TrainingRun:
    T.state.seed_everything(0)
    net, obj = T.models.prepare_model("raft_stereo", "tiny", "ros_dcb")
    data = T.data.TrainingSet(T.build_dataset("synthetic", size=(32, 64), num_samples=16, seed=0), seed=0)
    cfg = T.TrainConfig(obj.config, steps=steps, batch_size=2, iters=2, lr=1e-3)
    options = T.run.RunOptions(out, log_every=1, val_every=0, ckpt_every=0, progress="plain", tensorboard=False)
    return T.run.TrainingRun(T.TrainingModule(net, config=obj.config), data, cfg, options, settings={"steps": steps},
                         processes=T.run.Processes("cpu"))


def test_training_run_stopped_by_a_signal_resumes_bitwise(tmp_path, capsys):
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    whole = _training_run(tmp_path / "whole")
    whole.prepare()
    assert whole.run() == 0 and (tmp_path / "whole" / "model.pt").is_file()

    def interrupt(step, result):
        if step == 2:
            signal.raise_signal(signal.SIGINT)

    first = _training_run(tmp_path / "parts")
    first.prepare()
    assert first.run(hooks=[interrupt]) == 130  # polled before step 3, which ends the run: checkpoint at 3
    assert {sig: signal.getsignal(sig) for sig in handlers} == handlers  # given back
    assert not (tmp_path / "parts" / "model.pt").exists()
    second = _training_run(tmp_path / "parts")
    assert second.restore(T.state.load_training_checkpoint(tmp_path / "parts" / "checkpoint.pt")) == 3
    second.prepare()
    assert second.run() == 0
    text = capsys.readouterr().out
    assert "interrupted at step 3" in text and "resumed from" in text and "done: 1 steps" in text
    a, b = (T.state.load_training_checkpoint(tmp_path / name / "model.pt")["model"] for name in ("whole", "parts"))
    for k in a:
        assert torch.equal(a[k], b[k]), k
    rows = [json.loads(x) for x in (tmp_path / "parts" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3, 4]
