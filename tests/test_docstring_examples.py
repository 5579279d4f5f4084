"""Every ``>>>`` example in the library's docstrings runs and prints what it says (the API
pages render these examples as code)."""

import doctest
import importlib
import pkgutil

import pytest
import torch

PACKAGES = ("aml", "g3t", "fusion", "geometry")


def _modules():
    names = []
    for package in PACKAGES:
        pkg = importlib.import_module(package)
        names.append(package)
        for info in pkgutil.walk_packages(pkg.__path__, prefix=f"{package}."):
            names.append(info.name)
    return names


def _tests(name):
    try:
        module = importlib.import_module(name)
    except ImportError as err:  # an optional extra that this environment lacks
        pytest.skip(f"{name}: {err}")
    return [t for t in doctest.DocTestFinder().find(module) if t.examples]


def test_there_are_examples():
    assert sum(len(_tests(n)) for n in ("aml.head", "g3t.model")) >= 2


@pytest.mark.parametrize("name", [n for n in _modules() if not n.endswith("__main__")])
def test_docstring_examples_run(name):
    torch.manual_seed(0)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    for test in _tests(name):
        test.globs.setdefault("torch", torch)
        runner.run(test)
    result = runner.summarize(verbose=False)
    assert result.failed == 0, f"{name}: {result.failed} of {result.attempted} examples failed"
