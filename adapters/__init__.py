"""Vendored RAFT-Stereo (:mod:`stepreg.adapters.raft_stereo`) and IGEV-Stereo
(:mod:`stepreg.adapters.igev_stereo`), their specs, and the thin adapters that switch on stepwise
regression on any model (:func:`wrap`, :func:`stepwise_criterion`, :func:`attach_sru`, over the
record :func:`facts_of`), installed as ``stepreg.adapters``."""
if __name__ != "stepreg.adapters":  # e.g. `import adapters` with the repository root on sys.path
    raise ImportError(f"this package is stepreg.adapters: write `import stepreg.adapters` (or `from stepreg.adapters "
                      f"import ...`), not `import {__name__}`, which would load a second copy with its own model "
                      f"registry", name=__name__)

from .checkpoint import load_checkpoint
from .spec import ModelSpec, model_names, model_spec, register_model
from .raft_stereo.spec import RAFT_STEREO  # noqa: F401  (importing a family's spec registers it)
from .igev_stereo.spec import IGEV_STEREO  # noqa: F401
from .facts import facts_of
from .sru import attach_sru, feature_channels
from .wrapper import dict_call, wrap
from .criterion import stepwise_criterion

__all__ = ["wrap", "stepwise_criterion", "attach_sru", "feature_channels", "facts_of", "dict_call",
           "load_checkpoint", "ModelSpec", "register_model", "model_spec", "model_names"]
