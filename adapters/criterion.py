"""A drop-in replacement for upstream's ``sequence_loss`` (its call and result): the paper's objective
in an unchanged RAFT-Stereo / IGEV-Stereo training loop (docs/plugin.md shows the converted loop)."""
from __future__ import annotations

from typing import Any, Dict, Optional, Sequence, Tuple

import torch
from torch import nn

from stepreg.distributed import CountReduce
from stepreg import StepwiseConfig, StepwiseOutput, stepwise_loss
from stepreg.metrics import training_metrics

from .wrapper import StepwiseWrapper

__all__ = ["stepwise_criterion", "StepwiseCriterion"]


class StepwiseCriterion:
    """``criterion(preds, [init,] gt, valid, **ignored)`` → ``(loss, metrics)``, upstream's
    ``sequence_loss`` call and result, in the model's own sign:

    * ``preds``: the list of N full-resolution predictions the model returned, [B,C,H,W];
    * ``init``: IGEV-Stereo's ``disp_init_pred`` (present when four tensors are passed);
    * ``gt``: the ground truth in the predictions' sign, [B,1,H,W] (a C-channel flow: its first channel);
    * ``valid``: [B,H,W] or [B,1,H,W] (>= 0.5 valid);
    * upstream's keyword options (``loss_gamma``, ``max_flow``, ``max_disp``) are ignored.

    ``loss``: :func:`stepreg.stepwise_loss`'s total; ``metrics``: :func:`stepreg.training_metrics`
    (0-dim tensors). ``last`` holds the latest :class:`~stepreg.StepwiseOutput`, ``last_terms`` its loss parts.
    """

    def __init__(self, model: nn.Module, config: Optional[StepwiseConfig] = None, *,
                 count_reduce: CountReduce = None, **options: Any) -> None:
        if not isinstance(model, nn.Module):
            raise TypeError(f"model must be an nn.Module, got {type(model).__name__}")
        if config is not None and not isinstance(config, StepwiseConfig):
            raise TypeError(f"config must be a StepwiseConfig, got {type(config).__name__}")
        self.wrapper = StepwiseWrapper(model, **options)
        self.facts = self.wrapper.facts
        spec = self.wrapper.spec  # the family of the model's record (its m and max_disp)
        if config is None:
            config = StepwiseConfig.paper(m=spec.default_m, max_disp=spec.max_disp)
        self.config, self.count_reduce = config, count_reduce
        self.last: Optional[StepwiseOutput] = None
        self.last_terms = None
        self._gatherer = self.wrapper._gatherer.register()  # persistent: the loop calls the model itself
        self._device_ids = getattr(model, "device_ids", None) or ()

    def __call__(self, preds: Sequence[torch.Tensor], *tensors: Optional[torch.Tensor],
                 **upstream_options: Any) -> Tuple[torch.Tensor, Dict[str, torch.Tensor]]:
        if not isinstance(preds, (list, tuple)) or not preds:
            raise TypeError("preds must be the non-empty list of predictions the model returned")
        if not tensors or len(tensors) + ("valid" in upstream_options) > 3:
            raise TypeError("expected (preds, gt, valid) as RAFT-Stereo's sequence_loss or "
                            "(preds, init, gt, valid) as IGEV-Stereo's")
        if "valid" in upstream_options:
            tensors += (upstream_options.pop("valid"),)
        init, gt, valid = tensors if len(tensors) == 3 else (None, *tensors, None)[:3]
        unknown = set(upstream_options) - {"loss_gamma", "max_flow", "max_disp"}
        if unknown:
            raise TypeError(f"unexpected keyword arguments {sorted(unknown)}")
        prevs, deltas = self.wrapper.updates(self._gatherer.take(self._device_ids), list(preds))
        out = self.wrapper.assemble(init, list(preds), prevs, deltas)
        gt_pos = gt[:, :1] if self.facts.output_sign > 0 else -gt[:, :1]
        self.last = out
        self.last_terms = stepwise_loss(out, gt_pos, valid, config=self.config, count_reduce=self.count_reduce,
                                        return_terms=True)
        return self.last_terms.total, training_metrics(out, gt_pos, valid, max_disp=self.config.max_disp)

    def remove(self) -> None:
        """Take the recording hooks (and an SRU attached with ``sru=``) off the model."""
        self._gatherer.remove()
        if self.wrapper.sru_handle is not None:
            self.wrapper.sru_handle.remove()


def stepwise_criterion(model: nn.Module, config: Optional[StepwiseConfig] = None, **options: Any) -> StepwiseCriterion:
    """A replacement for upstream's ``sequence_loss`` on ``model`` (:class:`StepwiseCriterion`).

    Args:
        model: the model as the loop holds it (bare, ``nn.DataParallel`` or DDP; with
            ``sru=True``, the bare model before building DDP).
        config: the objective (default: ``StepwiseConfig.paper`` with the family's m and max_disp).
        options: ``count_reduce`` (:func:`stepreg.stepwise_loss`), ``sru`` (before building the
            optimizer), and the arguments of :class:`~stepreg.adapters.wrapper.StepwiseWrapper`.

    Example:
        >>> import torch
        >>> from stepreg.adapters import model_spec, stepwise_criterion
        >>> _ = torch.manual_seed(0)
        >>> model = model_spec("raft_stereo").build("tiny").train()
        >>> sequence_loss = stepwise_criterion(model)             # upstream's call, the paper's objective
        >>> left, right = (255 * torch.rand(1, 3, 32, 64) for _ in range(2))
        >>> flow_predictions = model(left, right, iters=3)        # RAFT-Stereo: flow = -disparity
        >>> flow, valid = -torch.full((1, 1, 32, 64), 4.0), torch.ones(1, 32, 64)
        >>> loss, metrics = sequence_loss(flow_predictions, flow, valid)
        >>> loss.dim(), sorted(metrics)
        (0, ['1px', '3px', '5px', 'epe'])
        >>> loss.backward()
        >>> sequence_loss.remove()
    """
    return StepwiseCriterion(model, config, **options)
