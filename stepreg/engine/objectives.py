"""Objectives by name: what ``--objective baseline|ros|ros_dcb|sru|reference``
means for a model family (the :class:`~stepreg.StepwiseConfig`, whether the SRU is
attached, its m), and a model built with it.

==============  ===============================================================
``baseline``    ``StepwiseConfig.baseline``: the upstream L1 sequence loss
                (IGEV-Stereo: with its SmoothL1 init term and max_disp 192)
``ros``         ``StepwiseConfig.paper`` with DCB off (``h=None``): ROS targets, and the
                paper's power schedule and low-resolution term (three changes from
                ``baseline``, not one)
``ros_target``  ``StepwiseConfig.baseline`` with ``segment=True``: the baseline with
                the ROS full-resolution targets and nothing else changed (normalized
                schedule, no low-resolution term, no DCB): ROS alone against ``baseline``
``ros_dcb``     ``StepwiseConfig.paper``: ROS + DCB (the paper's objective)
``sru``         ``StepwiseConfig.paper`` + the Stepwise Regression Unit attached
``reference``   ``StepwiseConfig.reference`` + SRU: the authors' released SR-Stereo
==============  ===============================================================

``m`` and ``max_disp`` come from the family's :class:`~stepreg.adapters.ModelSpec`
(RAFT-Stereo 5 and 700, IGEV-Stereo 2 and 192) unless ``m`` is given; the reference
preset keeps the authors' 192.
"""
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
    """Map an objective name (see the module docstring) to an :class:`Objective`.

    Args:
        name: one of ``OBJECTIVES``.
        model: a registered family (``"raft_stereo"``: m = 5, max_disp 700;
            ``"igev_stereo"``: m = 2, max_disp 192) or its :class:`~stepreg.adapters.ModelSpec`.
        m: overrides the clip-range unit (for the loss and the SRU).

    Examples:
        >>> from stepreg.engine import build_objective
        >>> objective = build_objective("sru", "igev_stereo")
        >>> objective.sru, objective.m, objective.config.max_disp
        (True, 2.0, 192.0)
    """
    spec = model_spec(model)
    if name not in OBJECTIVES:
        raise ValueError(f"objective must be one of {tuple(OBJECTIVES)}, got {name!r}")
    m = spec.default_m if m is None else _checks.positive("m", m)
    preset, overrides, sru = _RECIPES[name]
    limit = {} if preset == "reference" else {"max_disp": spec.max_disp}  # the authors' code keeps its 192
    config = getattr(StepwiseConfig, preset)(m=m, **limit, **overrides)
    return Objective(name, config, sru, m)


def check_sru_m(model: nn.Module, config: StepwiseConfig) -> None:
    """Raise ``ValueError`` when an attached SRU bounds the updates with another
    ``m`` than the objective's targets (``|Δ| <= 1.5 m`` must be the same m as
    the low-resolution targets' ``clip(…, ±1.5 m)``)."""
    sru = getattr(model, "sru", None)
    m = getattr(sru, "m", None)
    if m is not None and float(m) != float(config.m):
        raise ValueError(
            f"the attached SRU has m={float(m):g} but the objective has m={config.m:g}: build both with the same m "
            f"(attach_sru(model, m={config.m:g}) or StepwiseConfig.<preset>(..., m={float(m):g}))"
        )
