"""The ``>>>`` examples in the library's docstrings run and print what they show.

Collected here rather than with ``--doctest-modules`` so that every module is
imported by its one installed name (``stepreg.adapters.wrapper``, never
``adapters.wrapper``: that path refuses, see tests/test_architecture.py).
Every module of ``stepreg`` and ``stepreg.adapters`` is searched; the modules
listed in ``MUST_HAVE_EXAMPLES`` must have at least one example for each public
function and class named there.
"""
from __future__ import annotations

import doctest
import importlib
import io
import pkgutil

import pytest

import stepreg
import stepreg.adapters

FLAGS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE


def library_modules():
    names = []
    for package in (stepreg, stepreg.adapters):
        names.append(package.__name__)
        names += [info.name for info in pkgutil.walk_packages(package.__path__, package.__name__ + ".")]
    return sorted(set(names))


MODULES = library_modules()

MUST_HAVE_EXAMPLES = {
    "stepreg.edges": ["prewitt", "edge_target"],
    "stepreg.metrics": ["best_constant_epe", "counted_pixels", "disparity_metrics", "MetricAccumulator",
                        "training_metrics"],
    "stepreg.sru": ["range_control", "StepwiseRegressionUnit"],
    "stepreg.hooks": [""],  # "": the module (UpdateRecorder, attach_update_hook)
    "stepreg.reader": ["find_update_blocks", "unwrap"],
    "stepreg.dape.losses": ["edge_estimator_loss", "edge_estimator_bce_loss", "background_mask", "edge_aware_loss"],
    "stepreg.dape.sparsify": ["sparsify"],
    "stepreg.dape.estimator": ["EdgeEstimator", "scale_image"],
    "stepreg.data.io": ["atomic_write", "read_pfm", "read_kitti_disp", "read_image"],
    "stepreg.adapters.wrapper": ["wrap"],
    "stepreg.adapters.sru": ["attach_sru"],
    "stepreg.adapters.criterion": ["stepwise_criterion"],
    "stepreg.adapters.spec": ["register_model", "model_spec"],
    "stepreg.losses.stepwise": ["stepwise_loss", "StepwiseLoss"],
    "stepreg.losses.sequence": ["sequence_loss"],
    "stepreg.losses.clip_balanced": ["cb_l1_loss"],
    "stepreg.losses.config": ["StepwiseConfig"],
    "stepreg.targets": ["segment_targets", "clip_targets"],
    "stepreg.weights": ["balanced_weight", "sequence_weights"],
    "stepreg.engine.models": ["build_model"],
    "stepreg.engine.data": ["build_dataset"],
    "stepreg.engine.evaluate": ["evaluate"],
    "stepreg.data.padding": ["InputPadder"],
    "stepreg.engine.objectives": ["build_objective"],
    "stepreg.engine.recipe": ["build_optimizer"],
    "stepreg.engine.predict": ["predict"],
    "stepreg.engine.config": ["TrainConfig"],
}


def doctests(name):
    module = importlib.import_module(name)
    return [t for t in doctest.DocTestFinder().find(module, name) if t.examples]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples_run(name):
    runner = doctest.DocTestRunner(optionflags=FLAGS)
    out = io.StringIO()
    for test in doctests(name):
        runner.run(test, out=out.write)
    assert runner.failures == 0, out.getvalue()


@pytest.mark.parametrize("name", sorted(MUST_HAVE_EXAMPLES))
def test_public_functions_carry_examples(name):
    found = {t.name[len(name) + 1:] if t.name != name else "" for t in doctests(name)}
    missing = [obj for obj in MUST_HAVE_EXAMPLES[name] if obj not in found]
    assert not missing, f"{name}: no >>> example in the docstring of {missing}"
