"""The Python API: its public names, a run in this process read back from its folder, and
every Python block of docs/api.md and examples/custom_env.py, run as they are written."""

from __future__ import annotations

import dataclasses
import itertools
import math
import re
import runpy
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import nsres

ROOT = Path(__file__).resolve().parents[1]


def test_the_public_surface_is_what_all_names() -> None:
    for name in nsres.__all__:
        assert hasattr(nsres, name), name
    assert {"load_config", "run_local", "read_run", "register_env", "register_bc"} <= set(
        nsres.__all__
    )


def test_a_local_run_writes_a_folder_that_reads_back_the_same(tmp_path: Path) -> None:
    config = nsres.load_config("maze-es", {"run.generations": 2, "run.run_id": "api"})
    seen: list[dict[str, float]] = []
    result = nsres.run_local(config, progress=seen.append, out_dir=tmp_path)
    assert seen == result.metrics and len(result.metrics) == 2
    run = nsres.read_run(tmp_path / "api")
    assert run.config.run.run_id == "api" and len(run.rows) == 2
    for name, value in result.metrics[-1].items():  # every column run_local returns
        assert run.rows[-1][name] == value, name
    assert list(run.column("generation")) == [0.0, 1.0]
    with pytest.raises(nsres.ConfigError, match="already holds a run"):
        nsres.run_local(config, out_dir=tmp_path)
    with pytest.raises(
        nsres.ConfigError, match=r"run\.generations must be in \[1, 9223372036854775807\], got 0"
    ):
        nsres.load_config("maze-es", {"run.generations": 0})


def test_read_runs_reads_a_folder_of_runs_and_names_an_empty_one(tmp_path: Path) -> None:
    for seed in (0, 1):
        overrides = {"run.generations": 1, "run.run_id": f"s{seed}", "run.seed": seed}
        nsres.run_local(nsres.load_config("maze-es", overrides), out_dir=tmp_path / "runs")
    runs = nsres.read_runs(tmp_path / "runs")
    assert [r.config.run.seed for r in runs] == [0, 1]
    assert runs[1].rows == nsres.read_run(tmp_path / "runs" / "s1").rows
    globbed = sorted(str(p) for p in (tmp_path / "runs").glob("s*"))  # glob.glob's list
    assert [r.path for r in nsres.read_runs(globbed)] == [r.path for r in runs]
    reversed_ = nsres.read_runs((globbed[1],), globbed[0])  # tuples too, among paths
    assert [r.path for r in reversed_] == [r.path for r in runs[::-1]]
    for bad in (5, [globbed[0], 5]):
        with pytest.raises(TypeError, match=r"read_runs takes run folders' paths .*, got 5"):
            nsres.read_runs(bad)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="empty: not a run folder nor a folder of run"):
        nsres.read_runs(tmp_path / "empty")
    assert nsres.__version__ and nsres.__version__ in nsres.describe()


def test_a_local_run_refuses_a_folder_a_live_run_holds(tmp_path: Path) -> None:
    from common.storage.runlock import run_lock

    config = nsres.load_config("maze-es", {"run.generations": 1, "run.run_id": "live"})
    with (
        run_lock(tmp_path / "live", "live"),
        pytest.raises(nsres.ConfigError, match="is in use by another nsres"),
    ):
        nsres.run_local(config, out_dir=tmp_path)
    assert len(nsres.run_local(config, out_dir=tmp_path).metrics) == 1  # free once it ends


def test_a_stopped_local_run_resumes_to_the_same_metrics_and_theta(tmp_path: Path) -> None:
    """Stopped by an error in its progress callback after 2 generations, then resumed to 4:
    the same rows and final θ as a run of 4 never stopped; its best checkpoint plays."""
    config = nsres.load_config("maze-nsr-es-lid", {"run.generations": 4, "run.run_id": "r"})
    whole = nsres.run_local(config)

    def stop_after_two(row: dict[str, float]) -> None:
        if row["generation"] == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        nsres.run_local(config, progress=stop_after_two, out_dir=tmp_path)
    folder = tmp_path / "r"
    assert (folder / "checkpoints" / "latest.pt").exists()
    assert (folder / "checkpoints" / "best.pt").exists()
    with pytest.raises(nsres.ConfigError, match="resume=True"):
        nsres.run_local(config, out_dir=tmp_path)
    other = config.replace(**{"strategy.sigma": 0.5})
    with pytest.raises(nsres.ConfigError, match=r"strategy\.sigma: 0\.5 now, 0\.25 at start"):
        nsres.run_local(other, out_dir=tmp_path, resume=True)
    resumed = nsres.run_local(config, out_dir=tmp_path, resume=True)
    assert [r["generation"] for r in resumed.metrics] == [0, 1, 2, 3]
    for name in set(whole.metrics[0]) - {"wall_s"}:
        assert resumed.column(name).tolist() == whole.column(name).tolist(), name
    assert resumed.state == whole.state  # every θ, Adam moment and BC, the RNG, the weights
    run = nsres.read_run(folder)
    assert run.column("eval_return").tolist() == whole.column("eval_return").tolist()
    player = nsres.Player(folder)
    best = int(np.argmax([p.eval_return for p in player.state.parents]))
    assert player.parent == best
    assert isinstance(player.play(seed=3).episode_return, float)


def test_a_results_player_plays_the_final_parents_as_the_latest_checkpoint_does(
    tmp_path: Path,
) -> None:
    """Result.player() needs no folder; it plays what latest.pt's player plays."""
    config = nsres.load_config("maze-nsr-es-knn", {"run.generations": 2, "run.run_id": "p"})
    result = nsres.run_local(config, out_dir=tmp_path)
    returns = [p.eval_return for p in result.state.parents]
    assert result.player().parent == int(np.argmax(returns))
    for m in range(len(returns)):
        mine = result.player(m).play(seed=3)
        saved = nsres.Player(tmp_path / "p", checkpoint="latest", parent=m).play(seed=3)
        assert (mine.episode_return, mine.length) == (saved.episode_return, saved.length)
        assert np.array_equal(mine.bc, saved.bc)
    with pytest.raises(ValueError, match=r"parent 3 out of range: 3 parents \(0-2\)"):
        result.player(3)
    assert result.player(np.int64(1)).parent == 1
    for parent in (1.5, True, "1"):
        with pytest.raises(TypeError, match=f"parent is a parent's index .*, got {parent!r}"):
            result.player(parent)
    with pytest.raises(TypeError, match=r"parent is a parent's index .*, got '1'"):
        nsres.Player(tmp_path / "p", parent="1")
    for checkpoint in ("bestt", "p/checkpoints/none.pt", None):
        message = f"checkpoint {checkpoint!r} is not one: a checkpoint is 'best', 'latest' or a"
        with pytest.raises(ValueError, match=re.escape(message) + r" \.pt file path$"):
            nsres.Player(tmp_path / "p", checkpoint)
    latest = tmp_path / "p" / "checkpoints" / "latest.pt"
    assert nsres.Player(tmp_path / "p", latest).checkpoint == latest
    other = nsres.load_config("maze-nsr-es-knn", {"policy.hidden": [4]})
    with pytest.raises(ValueError, match=r"the state's θ has .* parameters, the policy of env"):
        nsres.StatePlayer(other, result.state)
    with pytest.raises(TypeError, match=r"takes a Config and a State .* got Config and dict"):
        nsres.StatePlayer(config, {})


def test_metrics_have_every_column_of_metrics_csv_and_a_typo_is_named() -> None:
    from common.storage.runfiles import METRIC_FIELDS

    result = nsres.run_local(nsres.load_config("maze-es", {"run.generations": 1}))
    assert set(result.metrics[0]) == set(METRIC_FIELDS)
    assert result.column("dropped_results").tolist() == [0.0]
    with pytest.raises(KeyError, match="no metrics column 'eval_retrun'; the columns: gen"):
        result.column("eval_retrun")


def test_on_generation_gets_each_generations_state_and_row_and_can_stop_the_run(
    tmp_path: Path,
) -> None:
    """θ per generation is the callback's to keep; raising in it stops the run after that
    generation's checkpoint, and resume=True goes on to the same end."""
    config = nsres.load_config("maze-nsr-es-lid", {"run.generations": 3, "run.run_id": "r"})
    seen: list[tuple[nsres.State, dict[str, float]]] = []
    result = nsres.run_local(config, on_generation=lambda s, row: seen.append((s, row)))
    assert [row["generation"] for _, row in seen] == [0, 1, 2]
    assert [s.generation for s, _ in seen] == [1, 2, 3]
    assert seen[-1][0] == result.state and [row for _, row in seen] == result.metrics
    thetas = [np.concatenate([p.theta for p in s.parents]) for s, _ in seen]
    assert all(not np.array_equal(a, b) for a, b in itertools.pairwise(thetas))  # kept, not reused

    def stop_at_one(state: nsres.State, row: dict[str, float]) -> None:
        if row["generation"] == 1:
            raise RuntimeError("enough")

    with pytest.raises(RuntimeError, match="enough"):
        nsres.run_local(config, out_dir=tmp_path, on_generation=stop_at_one)
    assert nsres.read_run(tmp_path / "r").column("generation").tolist() == [0, 1]
    assert nsres.run_local(config, out_dir=tmp_path, resume=True).state == result.state


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: nsres.run_local("maze-es"), "run_local takes a Config"),
        (lambda: nsres.load_config("maze-es", "run.generations=2"), "overrides are a dict"),
        (lambda: nsres.load_config(123), "a preset is a name or a path, got 123"),
        (lambda: nsres.load_config(""), "the preset is empty; give a name in configs/"),
        (lambda: nsres.run_local(MAZE, progress=3), "progress is True, False or a callable"),
        (lambda: nsres.run_local(MAZE, out_dir=5), "out_dir is a folder path, got 5"),
        (lambda: nsres.run_local(MAZE, resume=True), r"resume=True\) needs out_dir"),
        (
            lambda: nsres.run_local(MAZE, out_dir="runs", resume="no"),
            "resume is True or False, got 'no'",
        ),
        (lambda: nsres.run_local(MAZE, on_generation=1), "on_generation is a callable, got 1"),
        (
            lambda: nsres.run_local(MAZE, on_generation=lambda row: None),
            r"calls on_generation\(state, row\), and <lambda> cannot take that: too many",
        ),
        (
            lambda: nsres.run_local(MAZE, progress=lambda state, row: None),
            r"calls progress\(row\), and <lambda> cannot take that: missing a required",
        ),
        (
            lambda: nsres.run_local(dataclasses.replace(MAZE, strategy=_bad_sigma())),
            "strategy.sigma must be",
        ),
    ],
)
def test_bad_arguments_are_named_before_any_episode(call, message: str) -> None:
    with pytest.raises(nsres.ConfigError, match=message):
        call()


def test_a_noise_table_smaller_than_theta_is_named_before_any_episode(monkeypatch) -> None:
    from common.episodes import rollout

    config = MAZE.replace(**{"strategy.noise_table_size": 1024, "policy.hidden": [64, 64]})
    monkeypatch.setattr(rollout.Evaluator, "evaluate", lambda *a: pytest.fail("an episode"))
    with pytest.raises(
        ValueError, match=r"noise_table_size \(1,024\) is smaller than θ \(4,802 parameters"
    ):
        nsres.run_local(config)


MAZE = nsres.load_config("maze-es", {"run.generations": 1})


def _bad_sigma() -> Any:
    return dataclasses.replace(MAZE.strategy, sigma=-1.0)


def test_a_preset_can_be_given_as_a_path() -> None:
    from common.config import preset_path

    assert nsres.load_config(preset_path("maze-es")) == nsres.load_config("maze-es")


def test_an_unregistered_custom_bc_is_named() -> None:
    config = nsres.load_config("maze-es", {"novelty.bc_custom": "nobody-registered-this"})
    with pytest.raises(ValueError, match="'nobody-registered-this' is not registered"):
        nsres.run_local(config)


def python_blocks(path: Path) -> list[str]:
    """The ```python blocks of a Markdown file."""
    return re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S)


@pytest.mark.parametrize(
    ("page", "count", "folders"),
    [("docs/api.md", 4, {"api-demo", "api-more"}), ("README.md", 1, {"nb"})],
)
def test_every_python_block_of_the_api_page_and_readme_runs(
    page: str, count: int, folders: set[str], tmp_path: Path, monkeypatch, capsys
) -> None:
    monkeypatch.chdir(tmp_path)
    blocks = python_blocks(ROOT / page)
    assert len(blocks) == count
    for block in blocks:
        exec(compile(block, page, "exec"), {"__name__": "__docs__"})
    assert {p.parent.name for p in (tmp_path / "runs").glob("*/metrics.csv")} == folders


def test_the_example_runs(capsys) -> None:
    namespace = runpy.run_path(str(ROOT / "examples" / "custom_env.py"))
    rows = namespace["main"](2)
    assert len(rows) == 2 and rows[-1]["archive_size"] >= 2


# --- your own env and BC: mistakes named where they are made ---------------------------------


class Line(gym.Env):
    """A 1-D walk whose every output a test can spoil: reset's, step's, the reward."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    spoil = ""

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = 0.0
        obs = np.array([0.0], np.float32)
        return obs if self.spoil == "reset without info" else (obs, {})

    def step(self, action):
        self.x = float(np.clip(self.x + float(action[0]), -1.0, 1.0))
        obs = np.array([self.x, 0.0] if self.spoil == "wide obs" else [self.x], np.float32)
        obs = obs * np.nan if self.spoil == "nan obs" else obs
        reward = {"nan reward": math.nan, "none reward": None}.get(self.spoil, self.x)
        if self.spoil == "own unpacking":  # a bug of the env's own: its error, as it is
            obs, reward, *_ = self._unpack_five((obs, reward, False, False))
        if self.spoil == "old step":  # gym < 0.26: (observation, reward, done, info)
            return obs, reward, False, {}
        return obs, reward, False, False, {}

    def _unpack_five(self, values: tuple) -> tuple:
        obs, reward, terminated, truncated, info = values
        return obs, reward, terminated, truncated, info


nsres.register_env("tests/Line-v0", Line, disable_env_checker=True)
nsres.register_env("tests/WrappedLine-v0", Line, max_episode_steps=5)  # gymnasium's checks on
LINE = {"env.id": "tests/Line-v0", "env.timestep_limit": 5, "policy.hidden": [],
        "strategy.population": 4, "strategy.noise_table_size": 10_000,
        "run.generations": 1}  # fmt: skip


@pytest.mark.parametrize(
    ("spoil", "message"),
    [
        ("reset without info", r"reset\(\) must return \(observation, info\)"),
        ("old step", r"step\(\) must return \(observation, reward, terminated, truncated"),
        ("wide obs", r"an observation of shape \(2,\), where its observation_space says \(1,\)"),
        ("nan obs", "an observation with NaN or inf"),
        ("nan reward", "a reward of nan"),
        ("none reward", "a reward that is not a number: None"),
    ],
)
def test_an_env_that_breaks_gymnasiums_api_is_named(spoil: str, message: str, monkeypatch) -> None:
    monkeypatch.setattr(Line, "spoil", spoil)
    with pytest.raises(ValueError, match=f"env 'tests/Line-v0': {message}"):
        nsres.run_local(nsres.load_config(None, LINE))


def test_a_4_tuple_step_under_gymnasiums_wrappers_is_named(monkeypatch) -> None:
    """gymnasium's wrappers (its env checker, TimeLimit) unpack step() first: their
    'expected 5, got 4' is said as nsres says it, naming the env; the env's own is its own."""
    config = nsres.load_config(None, LINE | {"env.id": "tests/WrappedLine-v0"})
    monkeypatch.setattr(Line, "spoil", "old step")
    message = (
        r"env 'tests/WrappedLine-v0': step\(\) must return \(observation, reward, terminated,"
        r" truncated, info\), the 5 values gymnasium >= 0.26 expects; gymnasium could not"
        r" unpack it \(not enough values to unpack \(expected 5, got 4\)\)"
    )
    with pytest.raises(ValueError, match=message):
        nsres.run_local(config)
    monkeypatch.setattr(Line, "spoil", "own unpacking")
    with pytest.raises(ValueError, match=r"^not enough values to unpack \(expected 5, got 4\)$"):
        nsres.run_local(config)


def test_a_bc_recorder_reads_your_env_as_env_unwrapped() -> None:
    nsres.register_bc("line-x", lambda: nsres.FinalBC(lambda env, obs: [env.unwrapped.x]))
    config = nsres.load_config(None, LINE | {"novelty.bc_custom": "line-x"})
    assert nsres.run_local(config).metrics[-1]["archive_size"] >= 1


@pytest.mark.parametrize(
    ("summary", "message"),
    [
        (lambda env, obs: [math.nan], "has NaN or inf"),
        (lambda env, obs: [1e39], "has NaN or inf"),
        (lambda env, obs: "x", "is not an array of numbers"),
        (lambda env, obs: [], r"has shape \(0,\)"),
        (
            lambda env, obs: np.zeros(int(env.unwrapped.np_random.integers(1, 9))),
            r"is \d wide, its first was \d",
        ),
    ],
)
def test_a_bad_bc_is_named_with_its_name(summary, message: str) -> None:
    nsres.register_bc("bad", lambda: nsres.FinalBC(summary))
    config = nsres.load_config(None, LINE | {"novelty.bc_custom": "bad", "run.generations": 3})
    with pytest.raises(ValueError, match=f"novelty.bc_custom 'bad': result\\(\\) {message}"):
        nsres.run_local(config)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: nsres.register_env("Tetris-v0", Line), "names the ALE game 'tetris'"),
        (lambda: nsres.register_env("tests/L-v0", 42), "entry_point is the env's class"),
        (lambda: nsres.register_env("tests/L-v0", "no path"), "entry_point is the env's class"),
        (lambda: nsres.register_env(5, Line), "an env id is like 'my/Corridor-v0', got 5"),
        (lambda: nsres.register_bc("x", 42), "factory is a callable"),
        (lambda: nsres.register_bc(5, nsres.FinalBC), "a BC name is letters"),
    ],
)
def test_a_bad_registration_is_named_when_it_is_made(call, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        call()


def test_a_recorder_without_its_methods_is_named() -> None:
    nsres.register_bc("no-result", lambda: object())
    config = nsres.load_config(None, LINE | {"novelty.bc_custom": "no-result"})
    with pytest.raises(ValueError, match=r"'no-result': its recorder has no reset, step, result"):
        nsres.run_local(config)


@pytest.mark.parametrize(
    ("metrics", "error", "message"),
    [
        (b"\xff\xfe\x00garbage", ValueError, "is not text: not a metrics.csv"),
        (b"a,b\n1,2\n", ValueError, "has no generation column"),
    ],
)
def test_read_run_names_a_metrics_csv_nsres_did_not_write(
    tmp_path: Path, metrics: bytes, error: type, message: str
) -> None:
    config = nsres.load_config("maze-es", {"run.generations": 1, "run.run_id": "r"})
    nsres.run_local(config, out_dir=tmp_path)
    (tmp_path / "r" / "metrics.csv").write_bytes(metrics)
    with pytest.raises(error, match=message):
        nsres.read_run(tmp_path / "r")
    with pytest.raises(TypeError, match="read_run takes a run folder's path, got 5"):
        nsres.read_run(5)


class ReusedBuffer:
    """A recorder whose result() is its own buffer, overwritten by the next episode."""

    def __init__(self) -> None:
        self.buffer = np.zeros(1, np.float32)

    def reset(self, env: Any, obs: np.ndarray) -> None:
        self.buffer[:] = obs

    def step(self, env: Any, obs: np.ndarray) -> None:
        self.buffer[:] = obs

    def result(self) -> np.ndarray:
        return self.buffer


class CopiedBuffer(ReusedBuffer):
    def result(self) -> np.ndarray:
        return self.buffer.copy()


class ReusedObsLine(Line):
    """Line, its observations written into one buffer (gymnasium warns; some envs do it)."""

    def __init__(self) -> None:
        self.buffer = np.zeros(1, np.float32)

    def reset(self, *, seed=None, options=None):
        return self._into_buffer(super().reset(seed=seed))

    def step(self, action):
        return self._into_buffer(super().step(action))

    def _into_buffer(self, out: tuple) -> tuple:
        self.buffer[:] = out[0]
        return (self.buffer, *out[1:])


nsres.register_env("tests/ReusedObsLine-v0", ReusedObsLine, disable_env_checker=True)
NOVEL = {"strategy.algorithm": "ns-es", "run.generations": 3}


def assert_same_run(a: nsres.Result, b: nsres.Result) -> None:
    """The same metrics (the wall time aside) and the same final state."""
    assert len(a.metrics) == len(b.metrics)
    for name in set(a.metrics[0]) - {"wall_s"}:
        assert a.column(name).tolist() == b.column(name).tolist(), name
    kinds = [[(k, type(v)) for k, v in row.items()] for row in (a.metrics[0], b.metrics[0])]
    assert kinds[0] == kinds[1]  # a resumed run's rows read from metrics.csv: 0, not 0.0
    assert a.state == b.state


def test_a_bc_recorder_may_return_its_own_buffer() -> None:
    """Each BC is archived as it was when result() returned (the archive kept the buffer:
    every archived BC became the last episode's, and every novelty 0)."""
    nsres.register_bc("reused", ReusedBuffer)
    nsres.register_bc("copied", CopiedBuffer)
    reused, copied = (
        nsres.run_local(nsres.load_config(None, LINE | NOVEL | {"novelty.bc_custom": name}))
        for name in ("reused", "copied")
    )
    assert copied.column("knn_mean").min() > 0
    assert_same_run(reused, copied)


def test_final_bc_of_an_env_that_reuses_its_observation_buffer() -> None:
    nsres.register_bc("final-obs", lambda: nsres.FinalBC(lambda env, obs: obs))
    reused, fresh = (
        nsres.run_local(
            nsres.load_config(
                None, LINE | NOVEL | {"env.id": env_id, "novelty.bc_custom": "final-obs"}
            )
        )
        for env_id in ("tests/ReusedObsLine-v0", "tests/Line-v0")
    )
    assert fresh.column("knn_mean").min() > 0
    assert_same_run(reused, fresh)


# --- a run folder: checked before anything in it changes --------------------------------------


def folder_files(folder: Path) -> dict[str, bytes]:
    """Every file of a run folder but its lock, by path: to see that nothing changed."""
    return {
        str(p.relative_to(folder)): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != ".lock"
    }


def test_a_run_stopped_before_its_first_checkpoint_starts_afresh(
    tmp_path: Path, monkeypatch
) -> None:
    """Ctrl-C in generation 0's first episodes: the folder holds a config.toml and the
    initial parents' BCs, no checkpoint. resume=True says to start afresh, as ``nsres run
    --resume`` does; another config is refused before the archive (it was `ArchiveError:
    archive index 0 already holds a different BC`), the same one starts afresh."""
    from common.algorithm.tasks import Phase
    from common.local import LocalBackend

    config = nsres.load_config("maze-nsr-es-knn", {"run.generations": 2, "run.run_id": "r"})
    played = LocalBackend.evaluate

    def interrupted(self, phase, *args):
        if phase == Phase.TRAIN:
            raise KeyboardInterrupt
        return played(self, phase, *args)

    monkeypatch.setattr(LocalBackend, "evaluate", interrupted)
    with pytest.raises(KeyboardInterrupt):
        nsres.run_local(config, out_dir=tmp_path)
    monkeypatch.undo()
    before = folder_files(tmp_path / "r")
    assert "archive/archive.bin" in before and "checkpoints/latest.pt" not in before
    afresh = r"resume=True: no checkpoint at .* starts afresh without resume=True\)$"
    with pytest.raises(nsres.ConfigError, match=afresh):
        nsres.run_local(config, out_dir=tmp_path, resume=True)
    another = r"archive.bin holds the archive of another run \(run.seed: 0 on disk, 1 requested"
    with pytest.raises(nsres.ConfigError, match=another):
        nsres.run_local(config.replace(**{"run.seed": 1}), out_dir=tmp_path)
    assert folder_files(tmp_path / "r") == before
    assert_same_run(nsres.run_local(config, out_dir=tmp_path), nsres.run_local(config))


def test_a_run_stopped_between_its_first_row_and_checkpoint_starts_afresh(
    tmp_path: Path, monkeypatch
) -> None:
    """Killed after generation 0's metrics row, before its first checkpoint: the folder
    held a row, so a fresh start said "already holds a run; pass resume=True" and a resume
    "no checkpoint ... starts afresh without resume=True". A fresh start now plays that
    generation again, and the folder ends with one row per generation."""
    import common.storage.checkpoint as checkpoint

    config = nsres.load_config("maze-nsr-es-knn", {"run.generations": 2, "run.run_id": "r"})

    def killed(*args: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(checkpoint, "save_generation", killed)
    with pytest.raises(KeyboardInterrupt):
        nsres.run_local(config, out_dir=tmp_path)
    monkeypatch.undo()
    assert [row["generation"] for row in nsres.read_run(tmp_path / "r").rows] == [0]
    assert "checkpoints/latest.pt" not in folder_files(tmp_path / "r")
    result = nsres.run_local(config, out_dir=tmp_path)
    assert_same_run(result, nsres.run_local(config))
    assert len(nsres.read_run(tmp_path / "r").rows) == 2


@pytest.mark.parametrize(
    "overrides",
    [
        {"env.id": "nope/Nope-v0"},
        {"novelty.bc_custom": "nobody-registered-this"},
        {"policy.hidden": [64, 64], "strategy.noise_table_size": 1024},
        {"policy.hidden": [10**6, 10**6]},  # was torch's RuntimeError allocating 4 TB
    ],
)
def test_a_config_that_cannot_run_leaves_no_run_folder(tmp_path: Path, overrides) -> None:
    """The env, policy, BC and θ size are checked before the folder is made (read_runs
    listed the folder left behind as a run of 0 generations)."""
    config = nsres.load_config("maze-es", {"run.run_id": "bad"} | overrides)
    with pytest.raises(ValueError):
        nsres.run_local(config, out_dir=tmp_path)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("damage", ["missing", "short"])
def test_a_resume_without_the_runs_archive_changes_nothing(tmp_path: Path, damage: str) -> None:
    """It failed deep in novelty (`archive version 9 does not exist (size 0)`) after cutting
    metrics.csv back and rewriting config.toml."""
    config = nsres.load_config("maze-nsr-es-knn", {"run.generations": 2, "run.run_id": "r"})
    nsres.run_local(config, out_dir=tmp_path)
    archive = tmp_path / "r" / "archive" / "archive.bin"
    if damage == "missing":
        archive.unlink()
    else:
        archive.write_bytes(archive.read_bytes()[:-1])  # the last record torn
    before = folder_files(tmp_path / "r")
    size = int(nsres.read_run(tmp_path / "r").rows[-1]["archive_size"])
    held = "is missing, and" if damage == "missing" else f"holds {size - 1} of"
    message = f"resume=True: {archive} {held} the {size} BCs the checkpoint after 2 generations"
    with pytest.raises(nsres.ConfigError, match=re.escape(message)):
        nsres.run_local(config.replace(**{"run.generations": 3}), out_dir=tmp_path, resume=True)
    assert folder_files(tmp_path / "r") == before


@pytest.mark.parametrize("damage", ["missing", "emptied", "cut short", "last line torn"])
def test_a_resume_whose_metrics_lack_rows_the_checkpoint_has_done_changes_nothing(
    tmp_path: Path, damage: str
) -> None:
    """It resumed and appended after the gap, and read_run then refused the folder (`its
    first row is generation 3: the rows of generation 0–2 are missing`). With the file put
    back, the resume ends where a run never stopped ends."""
    config = nsres.load_config("maze-nsr-es-knn", {"run.generations": 3, "run.run_id": "r"})
    nsres.run_local(config, out_dir=tmp_path)
    metrics = tmp_path / "r" / "metrics.csv"
    text = metrics.read_text()
    lines = text.splitlines(True)
    metrics.write_text(
        {
            "missing": "",
            "emptied": "",
            "cut short": "".join(lines[:2]),
            "last line torn": text[:-20],
        }[damage]
    )
    if damage == "missing":
        metrics.unlink()
    before = folder_files(tmp_path / "r")
    longer = config.replace(**{"run.generations": 4})
    lacks = {
        "missing": "is missing: it held the rows of the 3 generations",
        "emptied": "lacks the rows of generations 0–2 of the 3",
        "cut short": "lacks the rows of generations 1–2 of the 3",
        "last line torn": "lacks the row of generation 2 of the 3",
    }[damage]
    message = f"resume=True: {metrics} {lacks}"
    with pytest.raises(nsres.ConfigError, match=re.escape(message)):
        nsres.run_local(longer, out_dir=tmp_path, resume=True)
    assert folder_files(tmp_path / "r") == before
    metrics.write_text(text)
    assert_same_run(nsres.run_local(longer, out_dir=tmp_path, resume=True), nsres.run_local(longer))
    assert nsres.read_run(tmp_path / "r").column("generation").tolist() == [0, 1, 2, 3]


def test_a_resume_to_fewer_generations_than_done_is_refused(tmp_path: Path) -> None:
    """It returned the rows done and wrote generations = 1 into config.toml, as
    ``nsres run --resume --generations 1`` did before it was refused the same way."""
    config = nsres.load_config("maze-es", {"run.generations": 2, "run.run_id": "r"})
    nsres.run_local(config, out_dir=tmp_path)
    before = folder_files(tmp_path / "r")
    fewer = r"run.generations = 1 is fewer than the 2 generations run r has done .*; give run"
    with pytest.raises(nsres.ConfigError, match=f"^resume=True: {fewer}.generations = 2 or more$"):
        nsres.run_local(config.replace(**{"run.generations": 1}), out_dir=tmp_path, resume=True)
    assert folder_files(tmp_path / "r") == before
    assert len(nsres.run_local(config, out_dir=tmp_path, resume=True).metrics) == 2


def test_stop_in_on_generation_ends_the_run_with_its_result(tmp_path: Path) -> None:
    """nsres.Stop returns the rows and state so far (the exception propagated: the results
    were lost); the folder resumes to the same end as a run never stopped."""
    config = nsres.load_config("maze-nsr-es-lid", {"run.generations": 3, "run.run_id": "r"})
    whole = nsres.run_local(config)

    def stop_at_one(state: nsres.State, row: dict[str, float]) -> None:
        if row["generation"] == 1:
            raise nsres.Stop

    for out_dir in (None, tmp_path):
        stopped = nsres.run_local(config, out_dir=out_dir, on_generation=stop_at_one)
        assert stopped.column("generation").tolist() == [0, 1]
        assert stopped.state.generation == 2
        assert stopped.column("eval_return").tolist() == whole.column("eval_return")[:2].tolist()
    assert nsres.read_run(tmp_path / "r").column("generation").tolist() == [0, 1]
    assert_same_run(nsres.run_local(config, out_dir=tmp_path, resume=True), whole)
