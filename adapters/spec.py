"""Model specs: everything the rest of stepreg needs to know about one family of iterative stereo
models (:class:`ModelSpec`), and their registry (:func:`register_model`, :func:`model_spec`,
:func:`spec_for`); ARCHITECTURE.md says how to add a family."""
from __future__ import annotations

from typing import Any, Dict, Iterator, List, Optional, Tuple

import torch
from torch import nn

from stepreg.reader import unwrap
from stepreg.losses import register_loss_defaults

__all__ = ["ModelSpec", "register_model", "model_spec", "spec_for", "model_names", "unwrap", "config_of",
           "config_factor", "describe", "measured_factor", "candidates"]


def config_of(model: nn.Module) -> Any:
    """The model's configuration: ours (``.config``) or upstream's argparse namespace (``.args``)."""
    cfg = getattr(model, "config", None)
    return cfg if cfg is not None else getattr(model, "args", None)


def config_factor(model: nn.Module) -> Optional[int]:
    """Full / update resolution as the model's config declares it, ``2 ** n_downsample``; None
    when it tells nothing (OpenStereo's configs answer ``None``)."""
    value = getattr(config_of(model), "n_downsample", None)
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= 6:
        return None
    return 2 ** value


class ModelSpec:
    """One family of iterative stereo models (subclass it, set the attributes, override what differs).

    Attributes:
        name: the registry key (``"raft_stereo"``), also the ``--model`` of the programs.
        title: human-readable name.
        presets: names of the configuration presets :meth:`build` takes.
        default_preset: the preset of the published checkpoints.
        default_m: the paper's clip-range unit m for this family (pixels).
        max_disp: ground-truth limit of the family's published loss (pixels).
        sign: the update blocks' estimate and updates are ``sign * disparity`` (RAFT-Stereo -1).
        output_sign: the family's returned predictions are ``output_sign * disparity``
            (RAFT-Stereo -1, IGEV-Stereo +1); measured on other models.
        structure: attribute names (submodules) every model of the family has;
            absent: names none has (:meth:`matches`).
        own_classes: this package's implementations, whose facts are known; any other
            model is measured (:func:`stepreg.adapters.probe.probe_model`).
        edge_input: what DAPE's edge estimator reads: ``"init"`` (the initial disparity of a
            one-update forward) or ``"final"`` (the final prediction).
        train_defaults: the family's upstream training recipe (``train_iters``,
            ``batch_size``, ``steps``, ``crop``), the defaults of ``examples/train.py``.
    """

    name: str = ""
    title: str = ""
    presets: Tuple[str, ...] = ()
    default_preset: str = ""
    default_m: float = 2.0
    max_disp: float = 192.0
    sign: float = 1.0
    output_sign: float = 1.0
    structure: Tuple[str, ...] = ("update_block",)
    absent: Tuple[str, ...] = ()
    own_classes: Tuple[type, ...] = ()
    edge_input: str = "final"
    train_defaults: Dict[str, Any] = {}

    def build(self, preset: Optional[str] = None) -> nn.Module:
        """A freshly initialised model of ``preset`` (default :attr:`default_preset`)."""
        raise NotImplementedError

    def check_preset(self, preset: Optional[str]) -> str:
        """``preset`` (or the default one), checked: ``ValueError`` naming the valid ones."""
        preset = self.default_preset if preset is None else preset
        if preset not in self.presets:
            raise ValueError(f"preset must be one of {self.presets} for {self.name}, got {preset!r}")
        return preset

    def matches(self, model: nn.Module) -> bool:
        """Whether ``model`` has every submodule of :attr:`structure` and none of :attr:`absent`."""
        return (bool(self.structure) and all(isinstance(getattr(model, a, None), nn.Module) for a in self.structure)
                and not any(hasattr(model, a) for a in self.absent))

    def multiple(self, model: nn.Module) -> int:
        """What the input's H and W must be divisible by."""
        return 32

    def min_size(self, model: nn.Module) -> Tuple[int, int]:
        """The smallest ``(H, W)`` the model takes (default: one :meth:`multiple` each way)."""
        return (self.multiple(model),) * 2

    def final_output(self, output: Any) -> torch.Tensor:
        """The final prediction ``[B,C,H,W]`` of a ``test_mode=True`` forward, in the model's sign:
        the largest 4-D tensor the output holds, the last of equals (RAFT-Stereo's ``(low-res flow,
        full-res flow)``). ``ValueError`` describing the output when it holds none."""
        def walk(x: Any, depth: int = 0) -> Iterator[torch.Tensor]:
            if isinstance(x, torch.Tensor) and x.dim() == 4:
                yield x
            elif depth < 3 and isinstance(x, (tuple, list, dict)):
                for item in (x.values() if isinstance(x, dict) else x):
                    yield from walk(item, depth + 1)

        found = list(walk(output))
        if not found:
            raise ValueError(f"cannot find the final prediction in the test-mode output of "
                             f"{self.title or self.name} ({describe(output)})")
        return max(reversed(found), key=lambda t: t.shape[-2] * t.shape[-1])


def candidates(output: Any) -> List[Tuple[Optional[torch.Tensor], List[torch.Tensor]]]:
    """Every ``(init, preds)`` a training-mode output could hold (three levels deep in tuples, lists,
    dicts): ``preds`` a list/tuple of same-shape ``[B,C,H,W]`` tensors; ``init`` the 4-D tensor
    before it in its tuple, or a dict value whose key names an init."""
    found: List[Tuple[Optional[torch.Tensor], List[torch.Tensor]]] = []

    def walk(x: Any, depth: int, init: Optional[torch.Tensor] = None) -> None:
        if (isinstance(x, (list, tuple)) and len(x) > 0 and all(isinstance(p, torch.Tensor) and p.dim() == 4 for p in x)
                and len({tuple(p.shape) for p in x}) == 1):  # per-update predictions: 4-D tensors of one shape
            found.append((init, list(x)))
        elif depth < 3 and isinstance(x, (tuple, list)):
            for i, item in enumerate(x):
                walk(item, depth + 1, next((t for t in x[:i] if isinstance(t, torch.Tensor) and t.dim() == 4), None))
        elif depth < 3 and isinstance(x, dict):
            init = next((v for k, v in x.items() if isinstance(v, torch.Tensor) and v.dim() == 4
                         and "init" in str(k).lower()), None)
            for value in x.values():
                walk(value, depth + 1, init)

    walk(output, 0)
    return found


def measured_factor(pred: torch.Tensor, low: torch.Tensor) -> Optional[int]:
    """``W / w`` of a prediction ``[..., H, W]`` and an update ``[..., h, w]`` when it equals
    ``H / h`` and is a whole number, else None."""
    (H, W), (h, w) = pred.shape[-2:], low.shape[-2:]
    if h < 1 or w < 1 or W % w or H % h or W // w != H // h:
        return None
    return W // w


def describe(x: Any) -> str:
    """A short description of a model output's structure, for error messages."""
    if isinstance(x, torch.Tensor):
        return f"tensor {list(x.shape)}"
    if isinstance(x, (list, tuple)):
        inner = ", ".join(describe(v) for v in x[:4]) + (", ..." if len(x) > 4 else "")
        return f"{type(x).__name__} of {len(x)}: ({inner})"
    if isinstance(x, dict):
        inner = ", ".join(f"{k!r}: {describe(v)}" for k, v in list(x.items())[:6]) + (", ..." if len(x) > 6 else "")
        return f"dict {{{inner}}}"
    return type(x).__name__


_REGISTRY: Dict[str, ModelSpec] = {}


def register_model(spec: ModelSpec, *, replace: bool = False) -> ModelSpec:
    """Add ``spec`` to the registry under ``spec.name`` (``ValueError`` if the name is taken,
    unless ``replace``) and its ``default_m`` / ``max_disp`` to the loss presets
    (``StepwiseConfig.paper(spec.name)``). Returns ``spec``.

    Example:
        >>> import stepreg
        >>> from stepreg.adapters import ModelSpec, model_names, model_spec, register_model
        >>> class MyStereo(ModelSpec):
        ...     name, title, default_m, max_disp = "my_stereo", "My-Stereo", 3.0, 400.0
        >>> spec = register_model(MyStereo())
        >>> model_spec("my_stereo") is spec, "my_stereo" in model_names()
        (True, True)
        >>> cfg = stepreg.StepwiseConfig.paper("my_stereo")
        >>> cfg.m, cfg.max_disp
        (3.0, 400.0)
        >>> register_model(MyStereo())
        Traceback (most recent call last):
            ...
        ValueError: a model spec named 'my_stereo' is already registered (pass replace=True)
        >>> from stepreg.adapters import spec as registry
        >>> del registry._REGISTRY["my_stereo"], stepreg.losses.MODEL_DEFAULTS["my_stereo"]  # tidy up
    """
    if not isinstance(spec, ModelSpec):
        raise TypeError(f"spec must be a ModelSpec, got {type(spec).__name__}")
    if not spec.name or not isinstance(spec.name, str):
        raise ValueError(f"spec.name must be a non-empty str, got {spec.name!r}")
    if spec.name in _REGISTRY and not replace:
        raise ValueError(f"a model spec named {spec.name!r} is already registered (pass replace=True)")
    register_loss_defaults(spec.name, m=spec.default_m, max_disp=spec.max_disp, replace=replace)
    _REGISTRY[spec.name] = spec
    return spec


def model_names() -> Tuple[str, ...]:
    """The registered family names, in registration order."""
    return tuple(_REGISTRY)


def model_spec(name: "str | ModelSpec", *, argument: str = "model") -> ModelSpec:
    """The spec registered as ``name`` (a spec is returned as it is); ``ValueError``
    naming ``argument`` and the registered names otherwise.

    Example:
        >>> spec = model_spec("igev_stereo")
        >>> spec.name, spec.default_m, spec.max_disp
        ('igev_stereo', 2.0, 192.0)
        >>> model_spec("no_such_model")
        Traceback (most recent call last):
            ...
        ValueError: model must be one of (...), got 'no_such_model' (register your own with ...)
    """
    if isinstance(name, ModelSpec):
        return name
    if not isinstance(name, str):
        raise TypeError(f"{argument} must be a model name (str) or a ModelSpec, got {type(name).__name__}")
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f"{argument} must be one of {model_names()}, got {name!r} "
                         f"(register your own with stepreg.adapters.register_model)") from None


def spec_for(model: nn.Module) -> ModelSpec:
    """The one registered spec that recognises ``model`` by its structure (:meth:`ModelSpec.matches`);
    ``ValueError`` saying what to pass when none, or several, do."""
    inner = unwrap(model)
    found = [spec for spec in _REGISTRY.values() if spec.matches(inner)]
    if len(found) == 1:
        return found[0]
    what = "no registered model spec recognises" if not found else "several model specs recognise"
    raise ValueError(f"{what} {type(inner).__name__}: pass kind= one of {model_names()} "
                     f"(or register a ModelSpec for it with stepreg.adapters.register_model)")
