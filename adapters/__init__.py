"""Vendored RAFT-Stereo and IGEV-Stereo, installed as ``stepreg.adapters``."""
