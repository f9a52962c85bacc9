"""``stepreg-pseudo-labels`` / ``python -m stepreg.cli.pseudo_labels``: DAPE step 2 on the
command line (docs/dape.md), with the model flags of :mod:`stepreg.cli.common`."""
from __future__ import annotations

import argparse
import os
import sys
from typing import Optional, Sequence

from stepreg.engine import generate_pseudo_labels
from stepreg.engine.outputs import OutputFolder, UserError, run_program
from stepreg.engine.models import load_estimator
from stepreg.engine.pseudo_labels import pairs_from_globs, read_pairs_file

from . import common

__all__ = ["build_parser", "main"]

_PROG = "stepreg-pseudo-labels"


def build_parser() -> argparse.ArgumentParser:
    """The command-line parser (see :func:`main`)."""
    p = argparse.ArgumentParser(
        prog=_PROG,
        description="DAPE step 2: write edge pseudo labels (8-bit PNG, round(255*edge)) for stereo pairs.",
        epilog="A stepreg checkpoint knows its model, preset, objective and m (and may carry the edge "
        "estimator): --checkpoint alone is enough. For published checkpoints pass --model / --config. "
        "Exit status: 0 when every pair was done or skipped, 1 when any failed, 2 for bad arguments, "
        "130 when interrupted (re-running resumes).",
    )
    common.add_model_arguments(p, checkpoint_required=True,
                               checkpoint_help="pre-trained stereo weights (stepreg, upstream or SR-Stereo)")
    common.add_width_argument(p)
    p.add_argument(
        "--estimator", default=None, metavar="FILE",
        help="EdgeEstimator state dict, or a full checkpoint with edge_estimator entries "
        "(default: the estimator --checkpoint carries)",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--left", nargs="+", metavar="GLOB", help="left images (glob(s), sorted; use with --right)")
    src.add_argument("--pairs", metavar="FILE", help="text file, one 'left right' per line, relative to --root")
    p.add_argument("--right", nargs="+", metavar="GLOB", help="right images (glob(s), sorted, zipped with --left)")
    p.add_argument("--root", required=True, help="dataset root; labels keep the left images' paths relative to it")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--overwrite", action="store_true", help="recompute existing labels (default: skip them)")
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Command-line entry point; returns the exit status (0 ok, 1 a pair failed, 2 bad arguments
    or output folder, 130 interrupted by Ctrl-C; every label written so far is complete, re-running
    resumes)."""
    return run_program(lambda: _main(argv), prog=_PROG)


def _main(argv: Optional[Sequence[str]]) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if args.left is not None and args.right is None:
            parser.error("--left needs --right")
        if args.pairs is not None and args.right is not None:
            parser.error("--right goes with --left, not with --pairs")
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2)
        return int(exc.code or 0) if not isinstance(exc.code, str) else 2
    try:
        device = common.check_model_arguments(args)
        if not os.path.isdir(args.root):
            raise ValueError(f"--root {args.root} is not a folder")
        pairs = (read_pairs_file(args.pairs, args.root) if args.pairs is not None
                 else pairs_from_globs(args.left, args.right))
        loaded = common.load_model_from_args(args, device)
        if args.estimator is None and loaded.estimator is None:
            raise ValueError(f"--checkpoint {args.checkpoint} carries no edge estimator: pass --estimator FILE")
        estimator = loaded.estimator if args.estimator is None else load_estimator(args.estimator)
        width = common.input_width(args, loaded.saved_config)
    except (ValueError, FileNotFoundError, ImportError) as exc:
        raise UserError(str(exc)) from None  # run_program: "stepreg-pseudo-labels: error: ...", exit 2
    print(f"{_PROG}: model {common.describe(loaded, device)}", file=sys.stderr)
    if width is not None:
        print(f"{_PROG}: the model sees each pair at width {width} (--width {args.width}; labels at the "
              "images' size)", file=sys.stderr)
    try:
        with OutputFolder(args.out, inputs={"--root": args.root}):  # held while it writes: a second run on the same --out is refused
            summary = generate_pseudo_labels(
                loaded.model, estimator, pairs, args.out, args.root, iters=args.valid_iters, device=device,
                overwrite=args.overwrite, kind=loaded.name, progress=True, amp=args.amp, width=width,
            )
    except KeyboardInterrupt:
        print(f"{_PROG}: interrupted; run the same command again to resume", file=sys.stderr)
        return 130
    return 0 if summary.ok else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
