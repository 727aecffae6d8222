"""The archive checks a novelty query's BCs against the run's BC form, which the master's
spec states, before it computes anything: a valid but heavy query (a BC of far more rows than
the run's step limit, or of another dtype) costs it a header check, not seconds of CPU."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from common import wire
from common.config import load_config
from common.storage.archive import Archive
from services.archive.service import ArchiveService
from services.master.spec import make_spec
from tests.conftest import CARTPOLE
from tests.support.messages import archive_head

RUN = "form"
FORM = wire.BcForm("uint8", 128, 10)


def ram(rows: int, seed: int = 0) -> np.ndarray:
    """A (rows, 128) RAM sequence."""
    return np.random.default_rng(seed).integers(0, 256, (rows, 128), dtype=np.uint8)


def service() -> ArchiveService:
    """A started service whose archive holds three RAM BCs of a run with a 10-step limit
    (its master states their chain)."""
    archive, bcs = Archive(), [ram(5, i) for i in range(3)]
    for i, bc in enumerate(bcs):
        archive.add(i, bc)
    master = lambda: archive_head(RUN, bcs)  # noqa: E731
    started = ArchiveService(RUN, archive, readers=1, form=FORM, master=master)
    started.start(threading.Event())
    return started


def query(bc: np.ndarray) -> wire.NoveltyQuery:
    """A novelty query of one BC against the whole archive."""
    return wire.NoveltyQuery(run=RUN, version=3, k=2, bcs=[wire.pack_bc(bc)], exclude=None,
                             lid_clip=True)  # fmt: skip


def test_a_query_that_fits_the_form_is_answered() -> None:
    assert isinstance(service().on_novelty(query(ram(10, 7))), wire.NoveltyReply)


@pytest.mark.parametrize(
    ("bc", "shown"),
    [
        (ram(5000), "uint8[5000, 128]"),
        (ram(5).astype(np.float64), "float64[5, 128]"),
        (np.zeros((5, 64), np.uint8), "uint8[5, 64]"),
    ],
)
def test_a_query_off_the_form_is_refused_before_any_distance(
    bc: np.ndarray, shown: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    s = service()

    def no_work(*_args: object, **_kwargs: object) -> None:
        raise AssertionError("novelty computed for a query off the form")

    monkeypatch.setattr(Archive, "novelty", no_work)
    reply = s.on_novelty(query(bc))
    assert isinstance(reply, wire.Error)
    assert f"{shown} is not uint8[1..10, 128]" in reply.reason and s.answered == 0


def test_the_masters_spec_states_the_form() -> None:
    spec, _ = make_spec(load_config(None, {**CARTPOLE, "run.run_id": RUN}))
    assert spec.bc_form == "float32[4]"
    assert wire.BcForm.parse(spec.bc_form) == wire.BcForm("float32", 4, None)
    assert wire.Spec.from_bytes(spec.to_bytes()).bc_form == "float32[4]"
    with pytest.raises(wire.WireError, match="is not dtype"):
        wire.Spec(run=RUN, config={}, num_params=1, ref_batch=None, created=0.0, bc_form="x")
