"""Objectives by name (:data:`OBJECTIVES`): what ``--objective`` means for a model family, its
:class:`~stepreg.StepwiseConfig` (``m``, ``max_disp``: the family's), whether the SRU is attached."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, Optional, Tuple, Union

from torch import nn

from stepreg import _checks
from stepreg.adapters import ModelSpec, model_spec
from stepreg import StepwiseConfig

__all__ = ["OBJECTIVES", "Objective", "build_objective", "check_sru_m"]

#: Every ``--objective`` value and what it builds.
OBJECTIVES: Dict[str, str] = {
    "baseline": "StepwiseConfig.baseline(model): the upstream L1 sequence loss "
                "(IGEV-Stereo: with its SmoothL1 init term and max_disp 192); no SRU",
    "ros": "StepwiseConfig.paper(model, h=None): ROS targets, power schedule and low-res term, DCB off; no SRU",
    "ros_target": "StepwiseConfig.baseline(model, segment=True): the baseline with ROS targets, nothing else "
                  "changed (normalized schedule, no low-res term, no DCB); no SRU",
    "ros_dcb": "StepwiseConfig.paper(model): ROS + DCB, the paper's objective; no SRU",
    "sru": "StepwiseConfig.paper(model) + the Stepwise Regression Unit attached (attach_sru)",
    "reference": "StepwiseConfig.reference(model) + SRU attached: the authors' released SR-Stereo",
}


@dataclass(frozen=True)
class Objective:
    """What an objective name means: ``config`` for :func:`stepreg.stepwise_loss`,
    ``sru`` (attach the Stepwise Regression Unit) and its ``m``."""

    name: str
    config: StepwiseConfig
    sru: bool
    m: float


# name -> (StepwiseConfig preset, overrides, SRU attached)
_RECIPES: Dict[str, Tuple[str, Dict[str, Any], bool]] = {
    "baseline": ("baseline", {}, False),
    "ros": ("paper", {"h": None}, False),
    "ros_target": ("baseline", {"segment": True}, False),
    "ros_dcb": ("paper", {}, False),
    "sru": ("paper", {}, True),
    "reference": ("reference", {}, True),
}


def build_objective(name: str, model: Union[str, ModelSpec], m: Optional[float] = None) -> Objective:
    """Map an objective name (one of :data:`OBJECTIVES`) to an :class:`Objective`.

    Args:
        model: a registered family or its :class:`~stepreg.adapters.ModelSpec`.
        m: overrides the family's clip-range unit (for the loss and the SRU).

    Examples:
        >>> from stepreg.engine import build_objective
        >>> objective = build_objective("sru", "igev_stereo")
        >>> objective.sru, objective.m, objective.config.max_disp
        (True, 2.0, 192.0)
    """
    spec = model_spec(model)
    _checks.one_of("objective", name, tuple(OBJECTIVES))
    m = spec.default_m if m is None else _checks.positive("m", m)
    preset, overrides, sru = _RECIPES[name]
    limit = {} if preset == "reference" else {"max_disp": spec.max_disp}  # the authors' code keeps its 192
    config = getattr(StepwiseConfig, preset)(m=m, **limit, **overrides)
    return Objective(name, config, sru, m)


def check_sru_m(model: nn.Module, config: StepwiseConfig) -> None:
    """Raise ``ValueError`` when an attached SRU bounds the updates with another ``m`` than
    the objective's targets."""
    m = getattr(getattr(model, "sru", None), "m", None)
    if m is not None and float(m) != float(config.m):
        raise ValueError(
            f"the attached SRU has m={float(m):g} but the objective has m={config.m:g}: build both with the same m "
            f"(attach_sru(model, m={config.m:g}) or StepwiseConfig.<preset>(..., m={float(m):g}))"
        )
