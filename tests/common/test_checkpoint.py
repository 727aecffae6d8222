"""Checkpoints: a saved state loads back whole, opens with weights_only, and resumes exactly."""

from __future__ import annotations

import dataclasses
import errno
from pathlib import Path

import numpy as np
import pytest
import torch

from common.algorithm.loop import run_generation
from common.algorithm.noise import NoiseTable
from common.algorithm.strategy import State, init
from common.episodes.rollout import Evaluator
from common.episodes.setup import reference_batch
from common.local import LocalBackend, run_local
from common.storage.archive import Archive
from common.storage.checkpoint import CheckpointError, load_checkpoint, save_checkpoint


def assert_same_value(a, b, where: str) -> None:
    """Equal values of equal types; arrays equal in dtype, shape and every element."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        assert isinstance(a, np.ndarray) and isinstance(b, np.ndarray), where
        assert a.dtype == b.dtype and a.shape == b.shape, where
        np.testing.assert_array_equal(a, b, err_msg=where)
    elif dataclasses.is_dataclass(a):
        assert type(a) is type(b), where
        for f in dataclasses.fields(a):
            assert_same_value(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}")
    elif isinstance(a, (tuple, list)):
        assert type(a) is type(b) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same_value(x, y, f"{where}[{i}]")
    else:
        assert a == b, where
        assert type(a) is type(b) or {type(a), type(b)} <= {int, float}, where


def assert_same_state(a: State, b: State) -> None:
    assert_same_value(a, b, "state")


@pytest.fixture
def trained(cartpole_config, tmp_path: Path):
    """(config, state after 2 generations, its archive path)."""
    cfg = cartpole_config(
        **{
            "strategy.algorithm": "nsra-es",
            "novelty.kind": "hybrid",
            "strategy.patience": 1,
            "run.generations": 2,
        }
    )
    archive = Archive(tmp_path / "archive")
    state = run_local(cfg, archive=archive)
    archive.close()
    return cfg, state, tmp_path / "archive"


def test_saved_state_loads_back_whole(trained, tmp_path: Path) -> None:
    _, state, _ = trained
    path = tmp_path / "state.pt"
    save_checkpoint(path, state, {"note": "after two generations", "step": 2})
    loaded, extra = load_checkpoint(path)
    assert_same_state(loaded, state)
    assert extra == {"note": "after two generations", "step": 2}
    # The RNG state continues identically.
    a, b = np.random.Generator(np.random.PCG64()), np.random.Generator(np.random.PCG64())
    a.bit_generator.state, b.bit_generator.state = state.rng, loaded.rng
    np.testing.assert_array_equal(a.integers(0, 2**62, 10), b.integers(0, 2**62, 10))
    assert not list(tmp_path.glob("*.tmp"))  # the temporary file was renamed away


def test_checkpoint_opens_with_weights_only(trained, tmp_path: Path) -> None:
    _, state, _ = trained
    path = tmp_path / "state.pt"
    save_checkpoint(path, state)
    blob = torch.load(path, weights_only=True)
    assert blob["format"] == "nsres-checkpoint"
    np.testing.assert_array_equal(blob["tensors"]["theta_0"].numpy(), state.parents[0].theta)


def test_fresh_state_round_trips(cartpole_config, tmp_path: Path) -> None:
    cfg = cartpole_config()
    state = init(cfg, [np.arange(5, dtype=np.float32), -np.arange(5, dtype=np.float32)], 3)
    assert state.best_return == -np.inf and state.parents[0].bc is None
    save_checkpoint(tmp_path / "s.pt", state)
    assert_same_state(load_checkpoint(tmp_path / "s.pt")[0], state)


def test_state_with_uint8_ram_bc_round_trips(cartpole_config, tmp_path: Path) -> None:
    cfg = cartpole_config(**{"strategy.meta_population": 1})
    state = init(cfg, [np.zeros(3, np.float32)], 0)
    bc = np.random.default_rng(0).integers(0, 256, (7, 128)).astype(np.uint8)
    state = dataclasses.replace(
        state, parents=(dataclasses.replace(state.parents[0], bc=bc, bc_index=4),)
    )
    save_checkpoint(tmp_path / "s.pt", state)
    assert_same_state(load_checkpoint(tmp_path / "s.pt")[0], state)


def test_resumed_run_matches_an_uninterrupted_one(cartpole_config, tmp_path: Path) -> None:
    overrides = {"strategy.algorithm": "nsra-es", "novelty.kind": "hybrid", "strategy.patience": 1}
    straight_archive = Archive()
    straight = run_local(
        cartpole_config(**overrides, **{"run.generations": 4}), archive=straight_archive
    )

    # First half, saved to disk together with its archive.
    cfg = cartpole_config(**overrides, **{"run.generations": 2})
    archive = Archive(tmp_path / "run")
    half = run_local(cfg, archive=archive)
    save_checkpoint(tmp_path / "run" / "state.pt", half)
    archive.close()
    del half

    # Second half in a "new process": everything rebuilt, the state and archive from disk.
    state, _ = load_checkpoint(tmp_path / "run" / "state.pt")
    archive = Archive(tmp_path / "run")
    noise = NoiseTable(cfg.strategy.noise_seed, cfg.strategy.noise_table_size)
    backend = LocalBackend(cfg, Evaluator(cfg, reference_batch(cfg), noise), archive)
    for _ in range(2):
        state, _ = run_generation(cfg, state, backend, noise)
    assert_same_state(state, straight)
    assert len(archive) == len(straight_archive)
    for a, b in zip(archive.bcs, straight_archive.bcs, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("damage", ["garbage", "empty", "truncated", "half", "flipped"])
def test_damaged_checkpoint_raises(trained, tmp_path: Path, damage: str) -> None:
    _, state, _ = trained
    path = tmp_path / "state.pt"
    save_checkpoint(path, state)
    blob = path.read_bytes()
    damaged = {
        "garbage": b"this is not a checkpoint" * 10,
        "empty": b"",
        "truncated": blob[:-100],
        "half": blob[: len(blob) // 2],
        "flipped": blob[:200] + bytes(b ^ 0xFF for b in blob[200:400]) + blob[400:],
    }[damage]
    path.write_bytes(damaged)
    with pytest.raises(CheckpointError) as raised:
        load_checkpoint(path)
    message = str(raised.value)
    assert "\n" not in message and len(message) < 400  # one short line
    reason = message.split(" is damaged or not a checkpoint: ")[-1]
    assert ". " not in reason and not reason.endswith(" is"), reason  # a whole first sentence


def test_missing_foreign_and_other_version_checkpoints_raise(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not an nsres checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")
    torch.save(
        {"format": "nsres-checkpoint", "version": 999, "meta": "{}", "tensors": {}},
        tmp_path / "future.pt",
    )
    with pytest.raises(CheckpointError, match="version 999"):
        load_checkpoint(tmp_path / "future.pt")


def test_checkpoint_error_is_a_value_error() -> None:
    assert issubclass(CheckpointError, ValueError)


def test_save_fsyncs_the_file_then_renames_then_fsyncs_the_folder(
    cartpole_config, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import os

    state = init(cartpole_config(), [np.arange(5, dtype=np.float32)] * 2, 3)
    events: list[tuple[str, str]] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd: int) -> None:
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    def replace(src, dst) -> None:
        events.append(("replace", str(dst)))
        real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    save_checkpoint(tmp_path / "latest.pt", state)
    # Without the last fsync a power loss after the rename could bring the old file back.
    assert events == [
        ("fsync", str(tmp_path / "latest.pt.tmp")),
        ("replace", str(tmp_path / "latest.pt")),
        ("fsync", str(tmp_path)),
    ]


def test_a_crash_before_the_rename_keeps_the_previous_checkpoint(
    cartpole_config, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import os

    first = init(cartpole_config(), [np.arange(5, dtype=np.float32)] * 2, 3)
    save_checkpoint(tmp_path / "latest.pt", first)
    second = dataclasses.replace(first, generation=first.generation + 1)

    def crash(*_args) -> None:
        raise KeyboardInterrupt  # the process dies here

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(tmp_path / "latest.pt", second)
    monkeypatch.undo()
    assert_same_state(load_checkpoint(tmp_path / "latest.pt")[0], first)


def _no_space(*_args: object, **_kwargs: object) -> None:
    raise OSError(errno.ENOSPC, "No space left on device")


def _no_space_in_the_zip(*_args: object, **_kwargs: object) -> None:
    try:
        _no_space()
    except OSError:  # as torch's zip writer does: the OSError is only the context
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos") from None


@pytest.mark.parametrize("fail", [_no_space, _no_space_in_the_zip])
def test_a_full_disk_is_one_error_naming_it_and_the_last_checkpoint_stays(
    trained, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, fail
) -> None:
    _, state, _ = trained
    path = tmp_path / "latest.pt"
    save_checkpoint(path, state, {"generation": "before"})
    monkeypatch.setattr(torch, "save", fail)
    with pytest.raises(CheckpointError, match=rf"cannot write checkpoint {path}: No space left"):
        save_checkpoint(path, state, {"generation": "after"})
    assert not list(tmp_path.glob("*.tmp"))
    assert load_checkpoint(path)[1] == {"generation": "before"}


def test_states_compare_with_eq_arrays_bit_for_bit(trained, tmp_path: Path) -> None:
    """``State == State`` raised ("truth value of an array is ambiguous") before Parent
    compared its arrays itself; a loaded checkpoint equals what was saved."""
    _, state, _ = trained
    save_checkpoint(tmp_path / "s.pt", state)
    loaded = load_checkpoint(tmp_path / "s.pt")[0]
    assert loaded == state
    first = state.parents[0]
    nudged = first.theta.copy()
    nudged[0] = np.nextafter(nudged[0], np.float32(np.inf))
    for changed in (
        dataclasses.replace(first, theta=nudged),
        dataclasses.replace(first, theta=first.theta.astype(np.float64)),
        dataclasses.replace(first, bc=None),
        dataclasses.replace(first, adam_t=first.adam_t + 1),
    ):
        other = dataclasses.replace(state, parents=(changed, *state.parents[1:]))
        assert other != state and changed != first
    assert first != "a parent" and (first == "a parent") is False


def test_a_save_cut_between_its_two_checkpoints_leaves_best_pt_right_after_a_resume(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The second checkpoint write of the run's best generation fails (a full disk, a kill):
    the resume ends with best.pt holding that generation's state, not an older one's."""
    import nsres
    from common.storage import checkpoint

    config = nsres.load_config("maze-nsr-es-lid", {"run.generations": 4, "run.run_id": "r"})
    states: list[State] = []
    whole = nsres.run_local(config, on_generation=lambda state, _row: states.append(state))
    returns = whole.column("eval_return").tolist()
    best = returns.index(max(returns))
    assert best >= 1 and max(returns[:best]) < returns[best]  # a new best, never tied after
    writes: list[Path] = []
    real_save = checkpoint.save_checkpoint

    def second_write_fails(path: Path, state: State, extra: dict | None = None) -> None:
        if state.generation == best + 1:
            writes.append(path)
            if len(writes) == 2:
                raise CheckpointError(f"cannot write checkpoint {path}: No space left")
        real_save(path, state, extra)

    monkeypatch.setattr(checkpoint, "save_checkpoint", second_write_fails)
    with pytest.raises(CheckpointError, match="No space left"):
        nsres.run_local(config, out_dir=tmp_path)
    monkeypatch.undo()
    resumed = nsres.run_local(config, out_dir=tmp_path, resume=True)
    assert resumed.state == whole.state
    saved, extra = load_checkpoint(tmp_path / "r" / "checkpoints" / "best.pt")
    assert saved == states[best] and extra["eval_return"] == returns[best]
