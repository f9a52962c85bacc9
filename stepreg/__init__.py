"""stepreg: SR-Stereo's stepwise-regression objective and DAPE for iterative stereo models."""
__version__ = "0.1.0"
