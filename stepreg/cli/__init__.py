"""Programs installed as console scripts (argparse + ``main`` over :mod:`stepreg.engine`),
and the command-line vocabulary the programs share (:mod:`stepreg.cli.common`).
``stepreg-pseudo-labels``: :mod:`stepreg.cli.pseudo_labels`."""
