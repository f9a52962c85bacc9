"""Every choice of SR-Stereo's stepwise objective, :class:`StepwiseConfig`, with
presets for the paper, the authors' code, the upstream baseline and DAPE fine-tuning."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Dict, Optional

from .. import _checks
from ..targets import DOWNSAMPLE_MODES
from ..weights import GAMMA_SCHEDULES

__all__ = ["StepwiseConfig", "MODEL_DEFAULTS", "WEIGHT_RESIDUALS", "register_loss_defaults"]

#: What the balanced weight's residual is measured to: the segment target or the ground truth.
WEIGHT_RESIDUALS = ("target", "gt")

#: Per-model values of the fields that depend on the model (the paper's m; the
#: ground-truth limit of each model's published loss), by family name: the two
#: families of the paper here, every other one added by register_loss_defaults,
#: which stepreg.adapters.register_model calls with the spec's numbers.
MODEL_DEFAULTS: Dict[str, Dict[str, float]] = {
    "raft_stereo": {"m": 5.0, "max_disp": 700.0},
    "igev_stereo": {"m": 2.0, "max_disp": 192.0},
}

#: The authors' released code, where it differs from the paper (the base of the reference and dape presets).
_REFERENCE = dict(gamma_schedule="normalized", dcb_init=True, dcb_low_res=False, weight_residual="gt", max_disp=192.0)


def register_loss_defaults(name: str, *, m: float, max_disp: float, replace: bool = False) -> None:
    """Make ``StepwiseConfig.paper(name)`` (and the other presets) know a model
    family's ``m`` and ``max_disp``. :func:`stepreg.adapters.register_model` calls it
    with the family's spec, so a registered family reaches the loss presets.

    Raises ``TypeError`` for a non-str name, ``ValueError`` for bad numbers or a
    name already registered with other numbers (unless ``replace``)."""
    if not isinstance(name, str) or not name:
        raise TypeError(f"name must be a non-empty str, got {name!r}")
    values = {"m": _checks.positive("m", m), "max_disp": _checks.positive("max_disp", max_disp, allow_inf=True)}
    if name in MODEL_DEFAULTS and MODEL_DEFAULTS[name] != values and not replace:
        raise ValueError(f"the loss defaults of {name!r} are {MODEL_DEFAULTS[name]}, not {values}: "
                         "pass replace=True to change them")
    MODEL_DEFAULTS[name] = values


@dataclass(frozen=True, kw_only=True)
class StepwiseConfig:
    """Every choice of the stepwise objective; presets :meth:`paper`, :meth:`reference`,
    :meth:`baseline` and :meth:`dape` (fine-tuning with DAPE's edge-aware loss).

    The two fields that depend on the model have no default: name the model in
    a preset, ``StepwiseConfig.paper("raft_stereo")`` (m = 5, max_disp = 700) or
    ``StepwiseConfig.paper("igev_stereo")`` (m = 2, max_disp = 192), or give
    both for another model (``StepwiseConfig.paper(m=3.0, max_disp=400.0)``;
    ``StepwiseConfig(m=..., max_disp=...)`` is the paper's objective).
    Per-model values: :data:`MODEL_DEFAULTS`.

    The fields are keyword-only, and every numeric field is checked: a bool or
    non-number raises ``TypeError``, a NaN, infinite or out-of-range value
    ``ValueError``; an unknown field given to a preset ``TypeError``, as to the
    constructor.

    Examples:
        >>> from stepreg import StepwiseConfig
        >>> cfg = StepwiseConfig.paper("raft_stereo")
        >>> cfg.m, cfg.max_disp, cfg.gamma_schedule
        (5.0, 700.0, 'power')
        >>> StepwiseConfig.reference("igev_stereo").weight_residual
        'gt'

    Attributes:
        m: clip-range unit in pixels, finite > 0 (paper: 5 for RAFT-Stereo, 2 for IGEV-Stereo).
        full_span: full-resolution step bound in units of m (6), finite > 0.
        low_span: low-resolution update bound in units of m (1.5), finite > 0.
        h: DCB exponent, finite >= 0; ``None`` = no DCB weight anywhere.
        max_weight: DCB cap (1.5), finite > 0.
        gamma: sequence decay (0.9), in (0, 1].
        gamma_schedule: ``"power"``: ``gamma^(N-k)`` (paper); ``"normalized"``:
            ``(gamma^(15/(N-1)))^(N-k)`` (the published code of RAFT-Stereo, IGEV-Stereo, SR-Stereo).
        segment: ROS on (targets ``prev + clip(gt − prev)``) or off (targets = gt).
        low_res: the low-resolution term on each update (needs prevs/deltas).
        init_coef: coefficient of the SmoothL1 term on the full-resolution
            initial disparity (used when ``init`` is given; 0 switches it off), finite >= 0.
        dcb_init: DCB weight on the init term, as the authors' code applies it:
            ``SmoothL1(w·init − w·gt)`` (paper: no weight on init).
        dcb_low_res: DCB weight on the low-resolution term (paper: yes; code: no).
        weight_residual: the residual the DCB weight is computed from:
            ``"target"`` = to the segmented target (paper), ``"gt"`` = to the true
            ground truth (the authors' code). For the low-res term "gt" means the
            unclipped ``gt_low − prev``.
        downsample: ground truth to the update resolution, ``"bilinear"`` (the
            paper and code) or ``"masked_mean"`` (sparse ground truth); see
            :func:`stepreg.targets.downsample_disparity`.
        max_disp: pixels with ``|gt| >= max_disp`` are invalid, > 0, ``inf``
            allowed (RAFT-Stereo 700, IGEV-Stereo and SR-Stereo 192).
        beta: SmoothL1 transition point (1), finite > 0.
    """

    m: float
    full_span: float = 6.0
    low_span: float = 1.5
    h: Optional[float] = 0.5
    max_weight: float = 1.5
    gamma: float = 0.9
    gamma_schedule: str = "power"
    segment: bool = True
    low_res: bool = True
    init_coef: float = 1.0
    dcb_init: bool = False
    dcb_low_res: bool = True
    weight_residual: str = "target"
    downsample: str = "bilinear"
    max_disp: float
    beta: float = 1.0

    def __post_init__(self) -> None:
        numbers = {
            "m": _checks.positive("m", self.m),
            "full_span": _checks.positive("full_span", self.full_span),
            "low_span": _checks.positive("low_span", self.low_span),
            "max_weight": _checks.positive("max_weight", self.max_weight),
            "gamma": _checks.number("gamma", self.gamma, low=0.0, low_open=True, high=1.0),
            "init_coef": _checks.non_negative("init_coef", self.init_coef),
            "max_disp": _checks.positive("max_disp", self.max_disp, allow_inf=True),
            "beta": _checks.positive("beta", self.beta),
        }
        if self.h is not None:
            numbers["h"] = _checks.non_negative("h", self.h)
        for name in ("segment", "low_res", "dcb_init", "dcb_low_res"):
            _checks.boolean(name, getattr(self, name))
        _checks.one_of("gamma_schedule", self.gamma_schedule, GAMMA_SCHEDULES)
        _checks.one_of("weight_residual", self.weight_residual, WEIGHT_RESIDUALS)
        _checks.one_of("downsample", self.downsample, DOWNSAMPLE_MODES)
        for name, value in numbers.items():  # stored as floats (m=5 -> 5.0)
            object.__setattr__(self, name, value)

    @classmethod
    def _preset(cls, preset: str, model: Optional[str], base: dict, overrides: dict) -> "StepwiseConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise TypeError(f"unknown StepwiseConfig field(s) {unknown}; fields are {sorted(names)}")
        values: Dict[str, Any] = {}
        if model is not None:
            if not isinstance(model, str):
                raise TypeError(f"model must be a model name (str), got {type(model).__name__}")
            if model not in MODEL_DEFAULTS:
                raise ValueError(f"model must be one of {tuple(MODEL_DEFAULTS)}, got {model!r}; "
                                 f"for another model give m= and max_disp=, or register its family "
                                 f"(stepreg.adapters.register_model)")
            values.update(MODEL_DEFAULTS[model])
        values.update(base)
        values.update(overrides)
        missing = [name for name in ("m", "max_disp") if name not in values]
        if missing:
            raise TypeError(
                f"StepwiseConfig.{preset}() needs the model: {preset}('raft_stereo') (m=5, max_disp=700) or "
                f"{preset}('igev_stereo') (m=2, max_disp=192), or {' and '.join(n + '=' for n in missing)} "
                f"for another model"
            )
        return cls(**values)

    @classmethod
    def paper(cls, model: Optional[str] = None, **overrides) -> "StepwiseConfig":
        """The paper's objective: ROS, DCB on both sequence terms (weight from the
        residual to the segmented target), no DCB on init, power schedule;
        ``model`` gives m and max_disp (:data:`MODEL_DEFAULTS`)."""
        return cls._preset("paper", model, {}, overrides)

    @classmethod
    def reference(cls, model: Optional[str] = None, **overrides) -> "StepwiseConfig":
        """The authors' released code (train_stereo.py): weight from the residual to
        the true gt, DCB inside the init SmoothL1, no DCB on the low-res term,
        normalized schedule, max_disp 192 (their loss's limit, whatever the
        model); ``model`` gives m."""
        return cls._preset("reference", model, _REFERENCE, overrides)

    @classmethod
    def dape(cls, model: Optional[str] = None, **overrides) -> "StepwiseConfig":
        """The authors' fine-tuning recipe for DAPE: ``reference(model)`` with the
        low-resolution clip term off (their code switches it off whenever the
        edge-aware loss is on, and on any KITTI set); add
        :func:`stepreg.dape.edge_aware_loss` to the total. Pass
        ``low_res=True, downsample="masked_mean"`` to keep the low-res term on
        sparse ground truth instead."""
        return cls._preset("dape", model, dict(_REFERENCE, low_res=False), overrides)

    @classmethod
    def baseline(cls, model: Optional[str] = None, **overrides) -> "StepwiseConfig":
        """The plain upstream objective (A/B control): L1 to gt with the normalized
        schedule, no ROS, no DCB, no low-res term; ``baseline("raft_stereo")`` is
        RAFT-Stereo's loss (max_disp 700), ``baseline("igev_stereo")`` with
        ``init`` IGEV-Stereo's (+ SmoothL1 on init, max_disp 192)."""
        base = dict(gamma_schedule="normalized", segment=False, h=None, low_res=False,
                    dcb_init=False, dcb_low_res=False)
        return cls._preset("baseline", model, base, overrides)
