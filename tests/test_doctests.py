"""The ``>>>`` examples in the package's docstrings run and print what they say."""

from __future__ import annotations

import doctest
import importlib
import pkgutil

import pytest

import ctc_cad


def _modules():
    names = []
    for sub in ("tasks", "storage", "workflows"):
        pkg = importlib.import_module(f"ctc_cad.{sub}")
        names.append(pkg.__name__)
        # walk_packages: subpackages (tasks/phantom/) and their modules too
        names += [m.name for m in pkgutil.walk_packages(pkg.__path__, prefix=f"{pkg.__name__}.")]
    return sorted(names)


MODULES = _modules()


def test_every_package_module_is_collected():
    # a renamed package directory must not silently leave its examples untested
    assert {"ctc_cad.tasks.pipeline", "ctc_cad.storage.volume", "ctc_cad.workflows.cli"} <= set(MODULES)
    assert "ctc_cad.tasks.phantom.plan" in MODULES


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    mod = importlib.import_module(name)
    res = doctest.testmod(mod, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE, verbose=False)
    assert res.failed == 0, f"{res.failed} of {res.attempted} examples failed in {name}"


def test_version_comes_from_the_distribution_metadata():
    from importlib.metadata import version

    assert ctc_cad.__version__ == version("ctc-cad")
