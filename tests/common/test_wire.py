"""The wire format: exact round trips, BC compression, and a clear WireError for bad input."""

from __future__ import annotations

import ast
import inspect
import zlib
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import pytest

from common import bus, wire
from common.algorithm.tasks import Phase, Task
from tests.support import messages

RUN = "run-1"
RNG = np.random.default_rng(1234)


def ram_sequence(steps: int) -> np.ndarray:
    """A slowly changing (T, 128) RAM sequence: a few counters tick, the rest stays put."""
    ram = np.zeros((steps, 128), dtype=np.uint8)
    ram[0] = RNG.integers(0, 256, 128, dtype=np.uint8)
    for t in range(1, steps):
        ram[t] = ram[t - 1]
        ram[t, RNG.integers(0, 128, 3)] += 1  # wraps at 256
    return ram


def job(**overrides: Any) -> wire.Job:
    """A valid Job; keyword overrides replace fields."""
    fields: dict[str, Any] = {
        "run": RUN,
        "job_id": 3,
        "generation": 1,
        "phase": "train",
        "parent": 2,
        "theta": RNG.standard_normal(1000).astype(np.float32),
        "archive_version": 5,
        "tasks": [Task(i, 17 * i, 1 - 2 * (i % 2), 2**63 - 1 - i) for i in range(4)],
        "sigma": 0.02,
        "timestep_limit": 2000,
    }
    return wire.Job(**{**fields, **overrides})


def result(**overrides: Any) -> wire.Result:
    """A valid Result carrying a RAM-sequence BC, every field off the factory's default so
    that a round trip which lost one would show; keyword overrides replace fields."""
    fields: dict[str, Any] = {
        "run": RUN, "worker": "host.lab-12-ab", "job_id": 3, "generation": 1, "task_id": 2,
        "episode_return": -12.5, "length": 40, "bc": ram_sequence(40), "knn": 3.5, "lid": 0.25,
    }  # fmt: skip
    return messages.result(**(fields | overrides))


def test_core_tasks_and_phases_travel_as_plain_ints_and_strings() -> None:
    # common.algorithm.tasks' Task and Phase are the wire's: a task is [task_id, noise_index, sign,
    # episode_seed] (numpy ints as plain ints), a phase its value, byte for byte.
    theta = np.zeros(3, np.float32)
    tasks = [Task(0, np.int64(7), 1, 2**63 - 1), Task(1, 7, np.int8(-1), 5)]
    msg = wire.Job(
        run=RUN,
        job_id=1,
        generation=0,
        phase=Phase.TRAIN,
        parent=0,
        theta=theta,
        archive_version=0,
        tasks=tasks,
        sigma=0.5,
        timestep_limit=9,
    )
    expected = {
        "v": wire.SCHEMA_VERSION,
        "type": "Job",
        "run": RUN,
        "job_id": 1,
        "generation": 0,
        "phase": "train",
        "parent": 0,
        "theta": {"dtype": "float32", "shape": [3], "data": theta.tobytes()},
        "archive_version": 0,
        "tasks": [[0, 7, 1, 2**63 - 1], [1, 7, -1, 5]],
        "sigma": 0.5,
        "timestep_limit": 9,
    }
    assert msg.to_bytes() == msgpack.packb(expected, use_bin_type=True)
    back = wire.Job.from_bytes(msg.to_bytes())
    assert back.phase is Phase.TRAIN and back.tasks == (Task(0, 7, 1, 2**63 - 1), Task(1, 7, -1, 5))
    assert all(type(t) is Task and type(t.noise_index) is int for t in back.tasks)
    assert wire.Task is Task and wire.Phase is Phase


def every_message() -> list[wire.Message]:
    """One valid instance of every message type."""
    bcs = [ram_sequence(30), RNG.standard_normal(4).astype(np.float32)]
    return [
        wire.Spec(
            run=RUN,
            config={
                "env": {"id": "Frostbite", "frame_skip": 4},
                "novelty": {"k": 10, "weights": [0.5, 1.0]},
                "flag": True,
            },
            num_params=1000,
            ref_batch=RNG.integers(0, 256, (2, 4, 8, 8), dtype=np.uint8),
            created=1.7e9,
        ),
        wire.Spec(run=RUN, config={}, num_params=4, ref_batch=None, created=0.0),
        job(),
        wire.Claim(run=RUN, worker="w1", job_id=3, max_tasks=8),
        wire.Grant(run=RUN, job_id=3, task_ids=[0, 5, 9], lease_s=600.0),
        wire.Grant(run=RUN, job_id=3, task_ids=[], lease_s=1.0),
        result(),
        result(bc=None),
        wire.NoveltyQuery(run=RUN, version=7, k=10, bcs=bcs, exclude=[-1, 3], lid_clip=False),
        wire.NoveltyQuery(run=RUN, version=0, k=1, bcs=bcs[:1], exclude=None, lid_clip=True),
        wire.NoveltyReply(run=RUN, version=7, knn=[1.5, 0.0], lid=[0.25, 2.0]),
        wire.ArchiveAdd(
            run=RUN, index=12, bc=ram_sequence(5), generation=4, parent=1, chain=bytes(32)
        ),
        wire.ArchiveAck(run=RUN, index=12, size=13, duplicate=False),
        wire.ArchiveInfo(run=RUN, size=13, path="/data/runs/run-1/archive"),
        wire.ArchiveInfo(run=RUN, size=13, path="", answered=7),
        wire.ArchiveHead(run=RUN, size=13, chain=bytes(range(32))),
        wire.ArchiveFetch(run=RUN, start=12),
        wire.ArchiveFetch(run=RUN, start=12, stop=20),
        wire.ArchiveRecords(run=RUN, start=12, size=14, bcs=[ram_sequence(5), ram_sequence(2)]),
        wire.ArchiveRecords(run=RUN, start=20, size=14, bcs=[]),
        wire.Status(
            run=RUN,
            generation=4,
            phase="eval",
            done=3,
            total=10,
            workers=2,
            eligible=1,
            archive_size=13,
            last_returns=[1.0, -2.5, 3.25],
            best_return=80.0,
        ),
        wire.Error(run=RUN, reason="archive version 99 does not exist (size 13)"),
    ]


@pytest.mark.parametrize("msg", every_message(), ids=lambda m: m.TYPE)
def test_every_message_round_trips_exactly(msg: wire.Message) -> None:
    data = msg.to_bytes()
    assert wire.decode(data) == msg
    assert type(msg).from_bytes(data) == msg
    assert wire.decode(data).to_bytes() == data


def test_every_message_type_is_covered() -> None:
    assert {m.TYPE for m in every_message()} == set(wire.MESSAGE_TYPES)


def test_theta_decodes_zero_copy_and_read_only() -> None:
    decoded = wire.decode(job().to_bytes())
    assert isinstance(decoded, wire.Job)
    assert decoded.theta.dtype == np.float32 and not decoded.theta.flags.writeable
    assert decoded.theta.base is not None  # a view on the received buffer, not a copy


def test_numpy_scalars_and_lists_are_normalised() -> None:
    msg = job(job_id=np.int64(9), sigma=np.float32(0.5), theta=[1.0, 2.0])
    assert type(msg.job_id) is int and type(msg.sigma) is float
    assert msg.theta.dtype == np.float32 and isinstance(msg.tasks, tuple)
    assert wire.decode(msg.to_bytes()) == msg


@pytest.mark.parametrize("steps", [1, 2, 17, 1000])
def test_pack_bc_round_trips_random_ram_exactly(steps: int) -> None:
    bc = RNG.integers(0, 256, (steps, 128), dtype=np.uint8)
    back = wire.unpack_bc(wire.pack_bc(bc))
    assert back.dtype == np.uint8 and back.shape == bc.shape
    np.testing.assert_array_equal(back, bc)


@pytest.mark.parametrize(
    "bc",
    [
        np.zeros((0, 128), np.uint8),
        RNG.integers(0, 256, 128, dtype=np.uint8),
        RNG.integers(0, 256, (9, 3), dtype=np.uint8),
        RNG.standard_normal(4).astype(np.float32),
        RNG.standard_normal((6, 2)).astype(np.float32),
        RNG.standard_normal(5),
        RNG.standard_normal((3, 7)),
    ],
    ids=lambda a: f"{a.dtype}{list(a.shape)}",
)
def test_pack_bc_round_trips_other_bcs_exactly(bc: np.ndarray) -> None:
    back = wire.unpack_bc(wire.pack_bc(bc))
    assert back.dtype == bc.dtype and back.shape == bc.shape
    np.testing.assert_array_equal(back, bc)


def test_pack_bc_compresses_a_slowly_changing_ram_sequence() -> None:
    ram = ram_sequence(2000)
    packed = wire.pack_bc(ram)
    assert packed["z"] is True and packed["delta"] == "sub"
    assert len(packed["data"]) < ram.nbytes / 10
    assert len(packed["data"]) < len(zlib.compress(ram.tobytes(), 1)) / 2  # delta pays off
    np.testing.assert_array_equal(wire.unpack_bc(packed), ram)


def test_pack_array_round_trips_with_and_without_compression() -> None:
    batch = RNG.integers(0, 256, (3, 4, 84, 84), dtype=np.uint8)
    for compress in (False, True):
        packed = wire.pack_array(batch, compress=compress)
        assert packed.get("z", False) is compress
        back = wire.unpack_array(packed)
        assert back.flags.writeable is compress  # raw data is a read-only zero-copy view
        np.testing.assert_array_equal(back, batch)


def test_big_endian_input_travels_as_little_endian() -> None:
    theta = np.arange(5, dtype=">f4")
    back = wire.unpack_array(wire.pack_array(theta))
    assert back.dtype == np.dtype("<f4")
    np.testing.assert_array_equal(back, theta)


# ---------------------------------------------------------------------------- bad input


def body_of(msg: wire.Message) -> dict[str, Any]:
    """The raw msgpack map of a message, for tampering."""
    return msgpack.unpackb(msg.to_bytes(), raw=False)


def tampered(msg: wire.Message, change: Callable[[dict[str, Any]], object]) -> bytes:
    """The message's bytes after ``change`` edited its raw map."""
    body = body_of(msg)
    change(body)
    return msgpack.packb(body, use_bin_type=True)


def raises(payload: bytes, match: str, cls: type[wire.Message] = wire.Message) -> None:
    """Decoding ``payload`` raises WireError whose message matches ``match``."""
    with pytest.raises(wire.WireError, match=match):
        cls.from_bytes(payload)


def test_garbage_truncated_empty_and_trailing_bytes_are_refused() -> None:
    good = job().to_bytes()
    raises(b"\xc1\x00garbage", "not valid msgpack: FormatError$")  # msgpack says nothing more
    raises(good[: len(good) // 2], "not valid msgpack: Unpack failed: incomplete input")
    raises(b"", "payload is empty")
    raises(good + b"\x00", "trailing bytes")
    raises(msgpack.packb([1, 2, 3]), "expected a msgpack map, got list")
    raises(msgpack.packb({1: 2}), "not valid msgpack: int is not allowed for map key")


def test_payload_above_max_payload_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    payload = job().to_bytes()
    monkeypatch.setattr(wire.messages, "MAX_PAYLOAD", 1000)
    raises(payload, r"payload of \d+ bytes > MAX_PAYLOAD=1000")
    with pytest.raises(wire.WireError, match=r"encoded size \d+ bytes > MAX_PAYLOAD"):
        job().to_bytes()


def test_version_and_type_are_checked() -> None:
    claim = wire.Claim(run=RUN, worker="w1", job_id=1, max_tasks=1)
    raises(tampered(claim, lambda b: b.update(v=1)), "unsupported schema version 1 .*v2")
    raises(tampered(claim, lambda b: b.update(v=3)), "unsupported schema version 3 .*v2")
    raises(tampered(claim, lambda b: b.pop("v")), "unsupported schema version None")
    raises(tampered(claim, lambda b: b.update(v=True)), "unsupported schema version True")
    raises(tampered(claim, lambda b: b.update(type="Pickle")), "unknown message type 'Pickle'")
    raises(claim.to_bytes(), "expected a Job message, got Claim", wire.Job)


def test_missing_and_extra_fields_are_named() -> None:
    raises(tampered(job(), lambda b: b.pop("sigma")), r"^Job: missing field\(s\) sigma$")
    raises(tampered(job(), lambda b: b.update(bogus=1)), r"^Job: unexpected field\(s\) bogus$")
    raises(
        tampered(job(), lambda b: (b.pop("tasks"), b.update(extra=0))),
        r"missing field\(s\) tasks; unexpected field\(s\) extra",
    )


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("job_id", "3", r"Job.job_id: expected an int, got str"),
        ("job_id", True, r"Job.job_id: expected an int, got bool"),
        ("job_id", -1, r"Job.job_id: -1 is outside \[0, "),
        ("generation", 2**63, r"Job.generation: 9223372036854775808 is outside"),
        ("phase", "dance", r"Job.phase: 'dance' is not one of init, train, eval, done"),
        ("phase", "done", r"Job.phase: 'done' is a Status phase"),
        ("sigma", 0.0, r"Job.sigma: 0.0 must be > 0"),
        ("sigma", float("nan"), r"Job.sigma: nan is not a finite number"),
        ("timestep_limit", 0, r"Job.timestep_limit: 0 is outside \[1, "),
        ("tasks", [[0, 1, 2, 3]], r"Job.tasks\[0\]: Task.sign: 2 is outside \[-1, 1\]"),
        ("tasks", [[0, 1, 1]], r"Job.tasks\[0\]: expected \[task_id, noise_index, sign"),
        ("tasks", [[0, 1, 1, 5], [0, 2, -1, 5]], r"Job.tasks: task ids are not unique"),
        ("tasks", {"0": 1}, r"Job.tasks: expected a list, got dict"),
        ("run", "bad run!", r"Job.run: 'bad run!' is not a valid run id"),
        ("run", "a/b", r"not a valid run id"),
        ("theta", msgpack.ExtType(1, b"x"), r"Job.theta: expected an array map, got ExtType"),
    ],
)
def test_bad_job_fields_are_named(field: str, value: object, match: str) -> None:
    raises(tampered(job(), lambda b: b.update({field: value})), match)


def _theta_map(**changes: Any) -> dict[str, Any]:
    return {**wire.pack_array(np.arange(10, dtype=np.float32)), **changes}


@pytest.mark.parametrize(
    ("theta", "match"),
    [
        (
            wire.pack_array(np.arange(10, dtype=np.float64)),
            r"Job.theta: dtype float64 not allowed here \(expected float32\)",
        ),
        (_theta_map(dtype="object"), r"Job.theta: dtype 'object' is not allowed"),
        (
            _theta_map(data=b"\x00" * 36),
            r"Job.theta: data has 36 bytes but float32 shape \[10\] "
            r"needs 40",
        ),
        (_theta_map(shape=[5, 2]), r"Job.theta: expected 1-D, got shape \[5, 2\]"),
        (_theta_map(shape=[wire.MAX_THETA + 1]), r"Job.theta: 50000001 entries > cap 50000000"),
        (_theta_map(shape=[2**40, 2**40]), r"needs \d+ bytes > MAX_PAYLOAD"),
        (_theta_map(shape=[-10]), r"shape must hold non-negative ints"),
        (_theta_map(data="text"), r"data must be bytes, got str"),
        (_theta_map(pickle=True), r"array map has unexpected keys \['pickle'\]"),
        (_theta_map(z=True), r"corrupt zlib data"),
        (_theta_map(z=1), r"z must be a bool"),
        (_theta_map(z=True, data=zlib.compress(bytes(4000))), r"does not inflate to exactly 40"),
        (_theta_map(delta="sub"), r"delta 'sub' is only defined as 'sub' on uint8"),
        (wire.pack_array(np.array([1.0, np.nan], np.float32)), r"Job.theta: contains NaN or inf"),
    ],
)
def test_bad_theta_arrays_are_named(theta: dict[str, Any], match: str) -> None:
    raises(tampered(job(), lambda b: b.update(theta=theta)), match)


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("episode_return", float("nan"), r"Result.episode_return: nan is not a finite number"),
        ("episode_return", float("inf"), r"Result.episode_return: inf is not a finite number"),
        ("knn", -0.5, r"Result.knn: -0.5 must be >= 0.0"),
        ("worker", "w/1", r"Result.worker: 'w/1' is not a valid id"),
        (
            "bc",
            {**wire.pack_bc(np.zeros((4, 128), np.uint8)), "shape": [wire.MAX_BC_STEPS + 1, 128]},
            r"Result.bc: BC shape \[100001, 128\] exceeds MAX_BC_STEPS",
        ),
        (
            "bc",
            wire.pack_array(np.zeros((2, 2, 2), np.uint8)),
            r"Result.bc: a BC is a 1-D or 2-D uint8/float32/float64 array, got uint8\[2, 2, 2\]",
        ),
        ("bc", wire.pack_array(np.zeros(3, np.int64)), r"Result.bc: a BC is a 1-D or 2-D"),
        (
            "bc",
            wire.pack_array(np.array([np.inf], np.float32)),
            r"Result.bc: BC contains NaN or inf",
        ),
    ],
)
def test_bad_result_fields_are_named(field: str, value: object, match: str) -> None:
    raises(tampered(result(), lambda b: b.update({field: value})), match)


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (
            lambda: result(episode_return=float("nan")),
            r"Result.episode_return: nan is not a finite number",
        ),
        (
            lambda: wire.Claim(run=RUN, worker="w", job_id=0, max_tasks=0),
            r"Claim.max_tasks: 0 is outside \[1, 1024\]",
        ),
        (lambda: wire.Claim(run=RUN, worker="w", job_id=0, max_tasks=1025), r"outside \[1, 1024\]"),
        (lambda: wire.Grant(run=RUN, job_id=0, task_ids=[1, 1], lease_s=1), r"not unique"),
        (
            lambda: wire.Grant(run=RUN, job_id=0, task_ids=[], lease_s=-1),
            r"Grant.lease_s: -1.0 must",
        ),
        (
            lambda: wire.NoveltyQuery(run=RUN, version=0, k=1, bcs=[], exclude=None, lid_clip=True),
            r"NoveltyQuery.bcs: 0 items, expected 1..16",
        ),
        (
            lambda: wire.NoveltyQuery(
                run=RUN,
                version=0,
                k=1,
                bcs=[np.zeros(2, np.float32)],
                exclude=[1, 2],
                lid_clip=True,
            ),
            r"NoveltyQuery.exclude: 2 entries for 1 BCs",
        ),
        (
            lambda: wire.NoveltyQuery(
                run=RUN,
                version=0,
                k=1,
                bcs=[np.zeros(2, np.float32)],
                exclude=[-2],
                lid_clip=True,
            ),
            r"NoveltyQuery.exclude\[0\]: -2 is outside",
        ),
        (
            lambda: wire.NoveltyReply(run=RUN, version=0, knn=[1.0], lid=[1.0, 2.0]),
            r"NoveltyReply: knn has 1 entries, lid 2",
        ),
        (
            lambda: wire.NoveltyReply(run=RUN, version=0, knn=[-1.0], lid=[1.0]),
            r"NoveltyReply.knn: has entries < 0.0",
        ),
        (
            lambda: wire.Status(
                run=RUN,
                generation=0,
                phase="train",
                done=0,
                total=0,
                workers=0,
                eligible=0,
                archive_size=0,
                last_returns=[0.0] * 65,
                best_return=0.0,
            ),
            r"Status.last_returns: 65 items, expected 0..64",
        ),
        (
            lambda: wire.Spec(
                run=RUN, config={"a": {1: 2}}, num_params=1, ref_batch=None, created=0
            ),
            r"Spec.config.a: map key 1 is not a string",
        ),
        (
            lambda: wire.Spec(run=RUN, config={"a": b"x"}, num_params=1, ref_batch=None, created=0),
            r"Spec.config.a: bytes is not a plain config value",
        ),
        (
            lambda: wire.Spec(
                run=RUN, config={}, num_params=1, created=0, ref_batch=np.zeros(3, np.float64)
            ),
            r"Spec.ref_batch: dtype float64 not allowed here \(expected float32 or uint8\)",
        ),
        (
            lambda: wire.ArchiveAck(run=RUN, index=0, size=1, duplicate=1),
            r"expected a bool, got int",
        ),
        (lambda: wire.Error(run=RUN, reason="x" * 5000), r"Error.reason: expected a string of at"),
    ],
)
def test_invalid_messages_cannot_be_built(make: Callable[[], object], match: str) -> None:
    with pytest.raises(wire.WireError, match=match):
        make()


def test_job_is_checked_against_its_spec() -> None:
    spec = wire.Spec(run=RUN, config={}, num_params=1000, ref_batch=None, created=0.0)
    job().validate_against(spec)
    with pytest.raises(wire.WireError, match=r"Job\.theta: 10 parameters but the spec says 1000"):
        job(theta=np.zeros(10, np.float32)).validate_against(spec)
    with pytest.raises(wire.WireError, match="the spec is for run 'other'"):
        job().validate_against(
            wire.Spec(run="other", config={}, num_params=1000, ref_batch=None, created=0.0)
        )


# ---------------------------------------------------------------------------- bounded decoding


def peak_bytes(action: Callable[[], object]) -> int:
    """Peak Python allocations (tracemalloc) while ``action`` runs, in bytes."""
    import tracemalloc

    tracemalloc.start()
    try:
        action()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def query_with(bcs: list[dict[str, Any]]) -> bytes:
    """A NoveltyQuery's bytes with its BCs replaced by raw (unchecked) array maps."""
    good = wire.NoveltyQuery(
        run=RUN, version=0, k=1, bcs=[np.zeros(2, np.float32)], exclude=None, lid_clip=True
    )
    return tampered(good, lambda b: b.update(bcs=bcs))


def zero_bc(rows: int, width: int = 1024) -> dict[str, Any]:
    """A compressed uint8 BC of zeros: tiny on the wire, rows × width bytes inflated."""
    return {
        "dtype": "uint8",
        "shape": [rows, width],
        "z": True,
        "data": zlib.compress(bytes(rows * width), 9),
    }


def test_one_bomb_bc_is_refused_before_anything_is_inflated() -> None:
    payload = query_with([zero_bc(100_000)])  # ~100 kB that would inflate to 102 MB
    assert len(payload) < 200_000
    peak = peak_bytes(lambda: raises(payload, r"NoveltyQuery.bcs\[0\]: .* MAX_INFLATE"))
    assert peak < 8 * 2**20


def test_the_packed_arrays_of_one_message_share_one_inflate_budget() -> None:
    each = wire.MAX_INFLATE // 1024 // 3  # three fit, four do not
    assert wire.decode(query_with([zero_bc(each)] * 3))
    payload = query_with([zero_bc(each)] * 4)
    peak = peak_bytes(lambda: raises(payload, r"NoveltyQuery.bcs\[3\]: .* MAX_INFLATE"))
    assert peak < wire.MAX_INFLATE + 2 * each * 1024 + 2**20  # three kept, one being copied


def test_a_query_keeps_the_bcs_it_inflated_and_a_result_only_the_packed_one() -> None:
    ram = ram_sequence(50)
    query = wire.decode(
        wire.NoveltyQuery(
            run=RUN, version=0, k=1, bcs=[ram], exclude=None, lid_clip=True
        ).to_bytes()
    )
    assert isinstance(query, wire.NoveltyQuery)
    kept = query.bcs[0]
    assert wire.unpack_bc(kept) is wire.unpack_bc(kept)  # inflated once, when decoded
    np.testing.assert_array_equal(wire.unpack_bc(kept), ram)
    got = wire.decode(result(bc=ram).to_bytes())
    assert isinstance(got, wire.Result) and type(got.bc) is dict  # compressed form only
    np.testing.assert_array_equal(wire.unpack_bc(got.bc), ram)


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (zlib.compress(bytes(40 * 128 - 1)), r"does not inflate to exactly 5120 bytes"),
        (zlib.compress(bytes(40 * 128 + 1)), r"does not inflate to exactly 5120 bytes"),
        (zlib.compress(bytes(40 * 128)) + b"x", r"does not inflate to exactly 5120 bytes"),
        (b"\x78\x9cnot zlib", r"corrupt zlib data"),
    ],
)
def test_a_result_bc_is_not_inflated_on_decoding_but_refused_when_unpacked(
    data: bytes, match: str
) -> None:
    bc = {**wire.pack_bc(ram_sequence(40)), "data": data}
    got = wire.Result.from_bytes(tampered(result(), lambda b: b.update(bc=bc)))
    assert got.bc == bc  # its header fits: decoding inflates nothing
    with pytest.raises(wire.WireError, match=rf"^bc: .*{match}"):
        wire.unpack_bc(got.bc)


def test_a_result_bc_whose_data_cannot_be_its_shape_is_refused_on_decoding() -> None:
    packed = wire.pack_bc(ram_sequence(40))
    too_much = {**packed, "data": bytes(40 * 128 + 40 * 128 // 1000 + 65)}
    raises(tampered(result(), lambda b: b.update(bc=too_much)), r"Result.bc: .* cannot inflate")
    raw = {"dtype": "uint8", "shape": [40, 128], "data": bytes(40 * 128 - 1)}
    raises(tampered(result(), lambda b: b.update(bc=raw)), r"Result.bc: data has 5119 bytes")
    bad_z = {**packed, "z": 1}
    raises(tampered(result(), lambda b: b.update(bc=bad_z)), r"Result.bc: z must be a bool")
    bad_delta = {**packed, "delta": "xor"}
    raises(tampered(result(), lambda b: b.update(bc=bad_delta)), r"Result.bc: delta 'xor'")


def test_msgpack_is_bounded_by_the_schema_before_it_expands() -> None:
    nested = msgpack.packb({"v": 1, "type": "Job", "tasks": [[[]] * 100_000] * 160})
    assert len(nested) > 16 * 10**6  # 16 M empty arrays would take over 1 GB as lists
    peak = peak_bytes(lambda: raises(nested, r"more than MAX_CONTAINERS=\d+ arrays and maps"))
    assert peak < 64 * 2**20
    raises(
        msgpack.packb({"v": 1, "type": "Job", "tasks": [0] * (wire.MAX_TASKS + 1)}),
        r"exceeds max_array_len",
    )
    raises(msgpack.packb({"v": 1, "type": "Error", "reason": "x" * 20_000}), r"exceeds max_str_len")
    raises(msgpack.packb({str(i): i for i in range(wire.MAX_MAP_LEN + 1)}), r"exceeds max_map_len")


def test_bc_form_checks_a_packed_bc_from_its_header() -> None:
    ram = wire.BcForm.of(np.zeros((1, 128), np.uint8), max_rows=60)
    assert ram == wire.BcForm("uint8", 128, 60) and ram.describe() == "uint8[1..60, 128]"
    ram.check(wire.pack_bc(ram_sequence(60)))
    for bad, match in [
        (None, r"no BC, expected uint8\[1..60, 128\]"),
        (wire.pack_bc(np.zeros((61, 128), np.uint8)), r"uint8\[61, 128\] is not"),
        (wire.pack_bc(np.zeros((5, 127), np.uint8)), r"uint8\[5, 127\] is not"),
        (wire.pack_bc(np.zeros((0, 128), np.uint8)), r"uint8\[0, 128\] is not"),
        (wire.pack_bc(np.zeros(128, np.uint8)), r"uint8\[128\] is not"),
        (wire.pack_bc(np.zeros((5, 128), np.float32)), r"float32\[5, 128\] is not"),
    ]:
        with pytest.raises(wire.WireError, match=match):
            ram.check(bad)
    obs = wire.BcForm.of(np.zeros(4, np.float32), max_rows=500)
    assert obs == wire.BcForm("float32", 4, None)
    obs.check(wire.pack_bc(np.ones(4, np.float32)))
    with pytest.raises(wire.WireError, match=r"float32\[5\] is not float32\[4\]"):
        obs.check(wire.pack_bc(np.ones(5, np.float32)))
    assert ram.max_packed_bytes() >= 60 * 128 and obs.max_packed_bytes() >= 16


# ---------------------------------------------------------------------------- keys


def test_keys_are_built_and_parsed_back() -> None:
    assert wire.spec_key(RUN) == "nsres/run-1/spec"
    assert wire.job_key(RUN) == "nsres/run-1/job"
    assert wire.current_job_key(RUN) == "nsres/run-1/job/current"
    assert wire.claim_key(RUN) == "nsres/run-1/claim"
    assert wire.claim_key(RUN, "w.1") == "nsres/run-1/claim/w.1"
    assert wire.claims_key(RUN) == "nsres/run-1/claim/**"
    assert wire.parse_key("nsres/run-1/claim/w.1") == (RUN, "claim", "w.1")
    assert wire.result_key(RUN, "w.1") == "nsres/run-1/result/w.1"
    assert wire.results_key(RUN) == "nsres/run-1/result/*"
    assert wire.novelty_key(RUN) == "nsres/run-1/archive/novelty"
    assert wire.archive_add_key(RUN) == "nsres/run-1/archive/add"
    assert wire.archive_info_key(RUN) == "nsres/run-1/archive/info"
    assert wire.archive_records_key(RUN) == "nsres/run-1/archive/records"
    assert wire.status_key(RUN) == "nsres/run-1/status"
    assert wire.alive_key(RUN, "worker", "w1") == "nsres/run-1/alive/worker/w1"
    assert wire.alive_role_key(RUN, "archive") == "nsres/run-1/alive/archive/*"
    assert wire.alive_keys(RUN) == "nsres/run-1/alive/**"
    assert wire.alive_keys() == "nsres/*/alive/**"
    assert wire.run_keys(RUN) == "nsres/run-1/**"
    assert wire.all_specs_key() == "nsres/*/spec"
    assert wire.all_keys() == "nsres/**"
    assert wire.parse_key("nsres/run-1/result/w.1") == (RUN, "result", "w.1")
    assert wire.parse_key("nsres/run-1/alive/worker/w1") == (RUN, "alive", "worker/w1")
    assert wire.parse_key("nsres/run-1/job/current") == (RUN, "job", "current")
    assert wire.parse_key("nsres/run-1/spec") == (RUN, "spec", "")


@pytest.mark.parametrize(
    ("key", "match"),
    [
        ("other/run-1/spec", "is not an nsres key"),
        ("nsres/run-1", "is not an nsres key"),
        ("nsres/bad.run/spec", "not a valid run id"),
        ("nsres/run-1/bogus", "unknown kind 'bogus'"),
        ("nsres/run-1/result", "bad suffix ''"),
        ("nsres/run-1/spec/extra", "bad suffix 'extra'"),
        ("nsres/run-1/alive/boss/x", "bad suffix 'boss/x'"),
        ("nsres/run-1/archive/delete", "bad suffix 'delete'"),
    ],
)
def test_foreign_keys_are_refused(key: str, match: str) -> None:
    with pytest.raises(wire.WireError, match=match):
        wire.parse_key(key)


def test_key_builders_validate_ids() -> None:
    with pytest.raises(wire.WireError, match="run: 'a/b' is not a valid run id"):
        wire.spec_key("a/b")
    with pytest.raises(wire.WireError, match="worker: 'w\\*' is not a valid id"):
        wire.result_key(RUN, "w*")
    with pytest.raises(wire.WireError, match="role: 'boss' is not one of master"):
        wire.alive_key(RUN, "boss", "x")
    assert wire.safe_id("my host:1234/x") == "my-host-1234-x"


# ---------------------------------------------------------------------------- describing


def test_describe_gives_one_line_with_array_digests() -> None:
    msg = job()
    line = wire.describe(msg)
    assert "\n" not in line and line.startswith("Job run=run-1 job_id=3 ")
    assert f"theta=float32[1000]#{wire.digest(msg.theta)}" in line
    assert "tasks=[(0,0,+1,9223372036854775807), (1,17,-1,9223372036854775806), " in line
    assert "phase=train" in line
    assert "bc=uint8[40, 128]#" in wire.describe(result())
    assert wire.describe_payload(b"\xc1").startswith("<rejected: not valid msgpack")
    assert wire.zenoh_cli_decoder(wire.job_key("run-1"), msg.to_bytes()) == line


def test_no_pickle_anywhere() -> None:
    for module in (wire, bus):
        tree = ast.parse(inspect.getsource(module))
        imported = {
            alias.name.split(".")[0]
            for node in ast.walk(tree)
            if isinstance(node, ast.Import | ast.ImportFrom)
            for alias in node.names
        } | {
            (node.module or "").split(".")[0]
            for node in ast.walk(tree)
            if isinstance(node, ast.ImportFrom)
        }
        assert not imported & {"pickle", "cPickle", "dill", "cloudpickle", "shelve", "marshal"}
        assert "allow_pickle" not in inspect.getsource(module)
    with pytest.raises(wire.WireError, match="dtype 'O' is not allowed"):
        wire.unpack_array({"dtype": "O", "shape": [1], "data": b"\x00" * 8})
