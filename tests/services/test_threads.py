"""Service processes run numpy's BLAS on one thread unless the environment says otherwise."""

from __future__ import annotations

import importlib
import os

import pytest

import services


@pytest.mark.parametrize(("given", "expected"), [(None, "1"), ("3", "3")])
def test_openblas_threads_default_to_one_and_the_environment_wins(
    monkeypatch: pytest.MonkeyPatch, given: str | None, expected: str
) -> None:
    if given is None:
        monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    else:
        monkeypatch.setenv("OPENBLAS_NUM_THREADS", given)
    importlib.reload(services)
    assert os.environ["OPENBLAS_NUM_THREADS"] == expected
