"""What a program reports while it runs: :class:`Reporter` (a tqdm bar or plain lines) and
:class:`Progress`, a training loop's progress as a :func:`~stepreg.engine.fit` hook."""
from __future__ import annotations

import contextlib
import math
import sys
import time
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Union

from .fit import LossLog
from .outputs import AppendLog
from .step import StepResult

__all__ = ["Reporter", "Progress"]


class Reporter:
    """Where a program's progress goes: a tqdm bar (``show="bar"``, or ``"auto"`` on a
    terminal; plain lines when tqdm is missing) or plain lines, on ``stream`` (default
    stdout). :meth:`line` prints (above the bar), :meth:`advance` moves one ``unit``
    (without a bar and with ``percent``, a line every ``percent`` % of ``total``).
    ``enabled=False`` (a DDP rank other than 0) reports nothing."""

    def __init__(self, total: int, *, start: int = 0, label: Optional[str] = None, unit: str = "step",
                 show: str = "plain", enabled: bool = True, stream=None, percent: Optional[int] = None) -> None:
        if show not in ("auto", "bar", "plain"):
            raise ValueError(f"show must be 'auto', 'bar' or 'plain', got {show!r}")
        self.total, self.start, self.enabled = int(total), int(start), bool(enabled)
        self.label, self.stream, self.percent = label, stream, percent
        self.count, self._shown, self.bar = 0, 0, None
        self.t0 = time.perf_counter()
        terminal = (stream if stream is not None else sys.stderr).isatty()
        if self.enabled and self.total > 0 and (show == "bar" or (show == "auto" and terminal)):
            with contextlib.suppress(ImportError):  # without tqdm: plain lines
                from tqdm import tqdm

                self.bar = tqdm(total=self.total, initial=self.start, dynamic_ncols=True, desc=label or unit,
                                unit=unit, file=stream)

    @property
    def seconds(self) -> float:
        """Wall seconds since the reporter was made."""
        return time.perf_counter() - self.t0

    def line(self, text: str) -> None:
        """Print a line (above the bar, if there is one)."""
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.write(text, file=self.stream)
        else:
            print(text, file=self.stream, flush=True)

    def advance(self, postfix: Optional[Dict[str, str]] = None) -> None:
        self.count += 1
        if self.bar is not None:
            self.bar.update(1)
            if postfix:
                self.bar.set_postfix(postfix, refresh=False)
        elif self.percent and self.total:
            shown = (100 * self.count // self.total) // self.percent
            if shown > self._shown:
                self._shown = shown
                self.line(f"{self.label}: {100 * self.count // self.total:3d}% ({self.count}/{self.total}) "
                          f"{self.seconds:.1f} s")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


class Progress(Reporter):
    """The progress of a training loop, as a :func:`~stepreg.engine.fit` hook (a :class:`Reporter`):
    every ``every`` steps (and at ``total``; 0: never) a line with the window's mean loss
    parts, the learning rate, seconds per step and the time left; with ``folder`` also
    ``folder/log.jsonl`` (``{"step", "lr", "loss/<part>"}``) and, with ``tensorboard``,
    TensorBoard scalars under ``folder/tensorboard`` (when it is installed).
    """

    PARTS = ("init", "clip", "full", "edge")

    def __init__(self, total: int, *, start: int = 0, every: int = 100, label: Optional[str] = None,
                 show: str = "plain", folder: Optional[Union[str, Path]] = None, tensorboard: bool = False,
                 enabled: bool = True) -> None:
        super().__init__(total, start=start, label=label or "train", show=show, enabled=enabled)
        self.every = int(every)
        self.prefix = f"  [{label}] " if label else ""
        self.log = LossLog(max(1, self.every))
        self.writer = self.jsonl = None
        if self.enabled and folder is not None:
            self.jsonl = AppendLog(Path(folder) / "log.jsonl")  # whole lines only, even on a full disk
            if tensorboard:
                with contextlib.suppress(ImportError):  # tensorboard not installed
                    from torch.utils.tensorboard import SummaryWriter

                    self.writer = SummaryWriter(log_dir=str(Path(folder) / "tensorboard"))

    def record(self, obj: Dict[str, Any]) -> None:
        """Append ``obj`` to ``log.jsonl`` (when there is one)."""
        if self.jsonl is not None:
            self.jsonl.write(obj)

    def scalars(self, prefix: str, values: Mapping[str, float], step: int) -> None:
        """TensorBoard scalars ``prefix/name`` (finite numbers only; when there is a writer)."""
        if self.writer is not None:
            for k, v in values.items():
                if isinstance(v, (int, float)) and math.isfinite(v):
                    self.writer.add_scalar(f"{prefix}/{k}", v, step)

    def __call__(self, step: int, result: StepResult) -> None:
        self.advance({k: f"{result.parts[k]:.3f}" for k in ("total", *self.PARTS) if k in result.parts})
        if not self.every:
            return
        self.log(step, result)
        if step == self.total:
            self.log.flush(step)
        if not (self.log.rows and self.log.rows[-1]["step"] == step):
            return
        mean = self.log.rows[-1]
        rate = self.seconds / max(step - self.start, 1)
        shown = self.PARTS + (("estimator",) if mean.get("estimator") else ())
        parts = " ".join(f"{k} {mean[k]:.4f}" for k in shown if k in mean)
        left = int(max(rate * (self.total - step), 0))
        eta = f"{left // 3600}:{left % 3600 // 60:02d}:{left % 60:02d}"
        skipped = f" | skipped {int(round(mean['skipped'] * self.every))}" if mean.get("skipped") else ""
        self.line(f"{self.prefix}step {step:>7d}/{self.total} | loss {mean['total']:.4f} ({parts}) | "
                  f"lr {result.lr:.2e} | {rate:.3f} s/step | ETA {eta}{skipped}")
        losses = {k: v for k, v in mean.items() if k != "step"}
        self.record({"step": step, "lr": result.lr, **{f"loss/{k}": v for k, v in losses.items()}})
        self.scalars("train", {**{f"loss_{k}": v for k, v in losses.items()}, "lr": result.lr}, step)

    def close(self) -> None:
        """Close the bar, the TensorBoard writer and the log (idempotent)."""
        super().close()
        for thing in (self.writer, self.jsonl):
            if thing is not None:
                thing.close()
        self.writer = self.jsonl = None
