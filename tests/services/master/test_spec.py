"""Whether a result fits the run, and whether two results agree: a train result's BC is
checked from its header alone, an eval or init result's BC (it joins the archive) must also
inflate to its shape, and a BC that does not inflate agrees with nothing."""

from __future__ import annotations

import re
import zlib

import msgpack
import numpy as np
import pytest

from common import wire
from common.algorithm.tasks import Phase
from services.master.spec import misfit
from services.master.verification import same_result
from tests.support import messages

FORM = wire.BcForm("uint8", 128, 50)


def ram(rows: int) -> np.ndarray:
    """A RAM sequence of rows steps."""
    return (np.arange(rows * 128, dtype=np.int64).reshape(rows, 128) % 7).astype(np.uint8)


def decoded(job: wire.Job, bc: object, **fields: object) -> wire.Result:
    """A result of task 0 of job carrying the raw packed bc, as the master decodes it."""
    body = msgpack.unpackb(messages.result_of(job, 0, bc=ram(40), **fields).to_bytes())
    return wire.Result.from_bytes(msgpack.packb({**body, "bc": bc}, use_bin_type=True))


CORRUPT = {"dtype": "uint8", "shape": [40, 128], "z": True, "delta": "sub",
           "data": zlib.compress(bytes(40 * 128 - 1))}  # fmt: skip
"""A BC whose header fits the form but whose data inflates one byte short."""


@pytest.mark.parametrize("phase", [Phase.EVAL, Phase.INIT])
def test_an_archive_bound_bc_that_does_not_inflate_to_its_shape_does_not_fit(phase: Phase) -> None:
    job = messages.job(phase=phase.value, timestep_limit=50)
    assert misfit(decoded(job, wire.pack_bc(ram(40))), job, FORM) is None
    problem = misfit(decoded(job, CORRUPT), job, FORM)
    assert problem is not None and "does not inflate to exactly 5120 bytes" in problem


def test_a_train_bc_is_checked_from_its_header_without_inflating() -> None:
    job = messages.job(phase="train", timestep_limit=50)
    assert misfit(decoded(job, CORRUPT), job, FORM) is None  # never used, never inflated
    for bad, why in [
        ({**CORRUPT, "shape": [51, 128]}, r"uint8\[51, 128\] is not uint8\[1..50, 128\]"),
        ({**CORRUPT, "shape": [40, 127]}, r"uint8\[40, 127\] is not"),
        (None, r"no BC, expected uint8\[1..50, 128\]"),
    ]:
        problem = misfit(decoded(job, bad), job, FORM)
        assert problem is not None and re.search(why, problem), problem
    problem = misfit(decoded(job, wire.pack_bc(ram(40)), length=51), job, FORM)
    assert problem == "length 51 > the timestep limit 50"


def test_a_bc_that_does_not_inflate_agrees_with_nothing_not_even_itself() -> None:
    job = messages.job(phase="train", timestep_limit=50)
    honest = decoded(job, wire.pack_bc(ram(40)))
    corrupt = decoded(job, CORRUPT)
    assert same_result(honest, decoded(job, wire.pack_bc(ram(40))))
    assert not same_result(honest, corrupt) and not same_result(corrupt, honest)
    assert not same_result(corrupt, decoded(job, CORRUPT))
    assert not same_result(honest, decoded(job, wire.pack_bc(ram(39))))
