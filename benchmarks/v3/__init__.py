"""Evidence v3 (issue 19): a pre-registered, resumable study of the paper's central claim.

* :mod:`.design`: every fixed choice (arms, recipe, tuning grid, seeds, steps, evaluation
  points and scenes, budget) and the ordered list of runs: the code-level mirror of
  ``benchmarks/results/v3/PLAN.md``;
* :mod:`.runs`: one training run over :func:`stepreg.engine.fit` (checkpointed every
  ``ckpt_every`` steps, resumed bitwise exactly), one DAPE estimator run, the automatic
  recipe selection, and the study loop;
* :mod:`.stats`: Student-t quantiles and CDF (numpy), paired t intervals, Holm;
* :mod:`.report`: ``REPORT.md`` from the result JSONs.

Entry point: ``python benchmarks/study_v3.py {run,list,sync,report}`` (a path script, so an
installed stepreg is imported, not the source folder beside it).
"""
