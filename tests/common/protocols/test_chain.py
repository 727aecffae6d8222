"""The archive's hash chain (``common.protocols.chain``): bound to the run, to every index,
dtype, shape and byte of each BC, and to their order."""

from __future__ import annotations

import numpy as np

from common.protocols.chain import DIGEST_BYTES, Chain, Head, genesis, link


def test_the_chain_starts_from_the_run_id() -> None:
    assert genesis("run-a") == genesis("run-a") != genesis("run-b")
    assert len(genesis("run-a")) == DIGEST_BYTES
    assert Chain("run-a").head == Head(0, genesis("run-a"))


def test_each_link_binds_the_index_dtype_shape_and_bytes() -> None:
    head, bc = genesis("r"), np.arange(6, dtype=np.uint8).reshape(2, 3)
    seen = {
        link(head, 0, bc),
        link(head, 1, bc),  # another index
        link(head, 0, bc.astype(np.float32)),  # another dtype, same values
        link(head, 0, bc.reshape(3, 2)),  # another shape, same bytes
        link(head, 0, bc.reshape(6)),
        link(head, 0, bc + 1),  # another byte
        link(genesis("s"), 0, bc),  # another run
    }
    assert len(seen) == 7
    assert link(head, 0, np.asfortranarray(bc)) == link(head, 0, bc)  # the values, not the layout


def test_a_chain_holds_its_prefixes_and_predicts_extensions() -> None:
    bcs = [np.full(4, i, np.float32) for i in range(5)]
    chain = Chain("r", bcs[:3])
    assert len(chain) == 3 and chain.head == Chain("r", bcs[:3]).head
    assert chain.holds(Chain("r", bcs[:2]).head) and chain.holds(Head(0, genesis("r")))
    assert not chain.holds(Chain("r", bcs[:4]).head)  # longer than it
    assert not chain.holds(Chain("r", [bcs[1], bcs[0]]).head)  # the order counts
    assert chain.after(3, bcs[3:]) == Chain("r", bcs).head.value and len(chain) == 3
    assert chain.extend(bcs[3]) == Chain("r", bcs[:4]).head.value
