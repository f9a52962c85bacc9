"""Layers both vendored models are built from, one concept per module.

* :mod:`.extractor`: the feature and context encoders (``BasicEncoder``,
  ``MultiBasicEncoder``), as upstream's ``core/extractor.py``;
* :mod:`.update`: the convolutional GRU, the flow / disparity head and the
  multi-level GRU step, as upstream's ``core/update.py``;
* :mod:`.config`: what the two model configs share (presets that take
  overrides, ``replace``, ``from_args``).

Model-specific code lives in :mod:`stepreg.adapters.raft_stereo` and
:mod:`stepreg.adapters.igev_stereo`.
"""
