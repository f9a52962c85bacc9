"""Benchmarks and the experiment grid (programs over :mod:`stepreg.engine`; run from the repository root)."""
