"""Layers both vendored models are built from."""
