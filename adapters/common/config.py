"""What the two model configs share: presets that take overrides, ``replace`` and ``from_args``.

:class:`ModelConfig` is the base of :class:`~stepreg.adapters.raft_stereo.RAFTStereoConfig`
and :class:`~stepreg.adapters.igev_stereo.IGEVStereoConfig`, both frozen
dataclasses that check every field in ``__post_init__`` (as
:class:`stepreg.StepwiseConfig`): a wrong type raises ``TypeError``, a bad value
``ValueError``, each naming the field.  Upstream passes the same options around
as an ``argparse.Namespace`` (``args``); :meth:`ModelConfig.from_args` reads one.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping, TypeVar

__all__ = ["ModelConfig"]

_Config = TypeVar("_Config", bound="ModelConfig")


class ModelConfig:
    """Base of the frozen model configs; it has no fields of its own.

    A subclass is a ``@dataclass(frozen=True)`` whose ``__post_init__`` checks
    every field with :mod:`stepreg._checks`: a wrong type (a bool or float for
    an int, a non-sequence for a tuple) raises ``TypeError``, a bad value
    ``ValueError``, each naming the field; sequences are stored as tuples.  Its
    presets are classmethods taking field overrides, built with :meth:`_preset`.
    """

    @classmethod
    def _check_names(cls, names: Mapping[str, Any]) -> None:
        fields = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        unknown = sorted(set(names) - fields)
        if unknown:
            raise TypeError(f"unknown {cls.__name__} field(s) {unknown}; fields are {sorted(fields)}")

    @classmethod
    def _preset(cls: type[_Config], base: Mapping[str, Any], overrides: Mapping[str, Any]) -> _Config:
        """A preset: the fields of ``base``, then ``overrides`` (which win), the rest at their defaults."""
        cls._check_names(overrides)
        return cls(**{**base, **overrides})

    def replace(self: _Config, **changes: Any) -> _Config:
        """A copy with some fields changed, validated again (``TypeError`` for an unknown field)."""
        self._check_names(changes)
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]

    @classmethod
    def given(cls: type[_Config], config: Any) -> _Config:
        """What a model's constructor does with its ``config`` argument: the default
        architecture for None, the config itself when it is one of ``cls`` (frozen and
        checked when built: nothing left to validate), ``TypeError`` otherwise."""
        if config is None:
            return cls()
        if not isinstance(config, cls):
            raise TypeError(f"config must be a {cls.__name__} ({cls.__name__}.from_args(args) reads an upstream "
                            f"namespace), got {type(config).__name__}")
        return config

    @classmethod
    def from_args(cls: type[_Config], args: Any) -> _Config:
        """Build from an upstream-style ``argparse.Namespace`` (any object with
        attributes, or a mapping).

        Fields the object lacks keep their defaults; attributes that are not
        fields (upstream's ``restore_ckpt``, ``valid_iters``, ...) are ignored;
        sequences such as upstream's ``hidden_dims`` list become tuples.
        """
        source = args if isinstance(args, Mapping) else vars(args)
        fields = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        return cls(**{k: v for k, v in source.items() if k in fields})
