"""Docstring examples of the modules that carry them run as written."""

import doctest

import pytest

import envs.pixelworld
import rwdr


@pytest.mark.parametrize("module", [rwdr, envs.pixelworld])
def test_docstring_examples_run(module):
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0
