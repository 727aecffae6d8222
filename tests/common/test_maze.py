"""The deceptive maze (common/episodes/maze.py): geometry, the trap, determinism, registration, the
env-behaviour BC, the exploration measures, the presets, and one tiny run end to end.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from common.algorithm.tasks import Task
from common.analysis import maze as maze_analysis
from common.config import BCKind, load_config
from common.episodes import maze
from common.episodes.bc import EnvBehaviour, make_recorder
from common.episodes.envs import GymEnv, make_env
from common.episodes.rollout import Evaluator, env_from_config
from common.episodes.setup import initial_thetas
from common.local import run_local
from common.storage.archive import Archive
from common.storage.runfiles import RunFiles
from common.wire import pack_bc, unpack_bc
from services.bench.maze import benchmark
from services.experiments.maze_figure import draw

ARMS = {
    "maze-es": ("es", "knn"),
    "maze-ns-es-knn": ("ns-es", "knn"),
    "maze-nsr-es-knn": ("nsr-es", "knn"),
    "maze-ns-es-lid": ("ns-es", "lid"),
    "maze-nsr-es-lid": ("nsr-es", "lid"),
    "maze-nsr-es-hybrid": ("nsr-es", "hybrid"),
}


def play(controller, steps: int = maze.HORIZON) -> tuple[list[tuple[float, float]], float, bool]:
    """Drive a fresh env with controller(x, y) -> action; (positions, return, reached goal)."""
    env = maze.HardMazeEnv()
    env.reset(seed=0)
    positions, total, done = [(env.x, env.y)], 0.0, False
    for _ in range(steps):
        _, reward, done, _, _ = env.step(np.asarray(controller(env.x, env.y), np.float32))
        positions.append((env.x, env.y))
        total += reward
        if done:
            break
    return positions, total, done


def around_the_wall(x: float, y: float) -> tuple[float, float]:
    """A hand-made solution: up and right (sliding under the wall) until above it, then up-left."""
    return (1.0, 1.0) if y < maze.TRAP[1] else (-1.0, 1.0)


def towards_goal(x: float, y: float) -> tuple[float, float]:
    """Reward-following: always move straight at the goal."""
    dx, dy = maze.GOAL[0] - x, maze.GOAL[1] - y
    norm = math.hypot(dx, dy)
    return dx / norm, dy / norm


def test_the_wall_blocks_an_agent_pushing_straight_at_it() -> None:
    positions, _, done = play(lambda x, y: (0.0, 1.0))
    assert not done
    assert all(y < maze.TRAP[1] for _, y in positions)
    assert positions[-1][1] == pytest.approx(maze.TRAP[1], abs=1e-5)  # it slid up to the wall


def test_no_move_crosses_a_wall_under_random_actions() -> None:
    rng = np.random.default_rng(7)
    env = maze.HardMazeEnv()
    env.reset(seed=0)
    for _ in range(20_000):
        x0, y0 = env.x, env.y
        _, _, done, _, _ = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        x1, y1 = env.x, env.y
        assert not maze.crosses_wall((x0, y0), (x1, y0)), (x0, y0, x1, y1)  # the x leg
        assert not maze.crosses_wall((x1, y0), (x1, y1)), (x0, y0, x1, y1)  # then the y leg
        assert 0.0 < x1 < maze.SIZE and 0.0 < y1 < maze.SIZE
        if done:
            env.reset(seed=0)


def test_crosses_wall_on_hand_made_segments() -> None:
    assert maze.crosses_wall((1.0, 5.0), (1.0, 7.0))  # through the wall
    assert not maze.crosses_wall((8.0, 5.0), (8.0, 7.0))  # through the gap
    assert maze.crosses_wall((5.0, 5.0), (11.0, 5.0))  # out of the world


def test_the_goal_ends_the_episode_and_the_return_is_the_distance_gained() -> None:
    positions, total, done = play(around_the_wall)
    assert done and len(positions) - 1 < maze.HORIZON
    final = math.dist(positions[-1], maze.GOAL)
    assert final <= maze.GOAL_RADIUS
    assert total == pytest.approx(math.dist(maze.START, maze.GOAL) - final)
    assert total >= maze.SUCCESS_RETURN
    print(f"hand-made route: {len(positions) - 1} steps")  # 29


def test_the_trap_is_a_dead_end_nearer_the_goal_than_the_start() -> None:
    assert math.dist(maze.TRAP, maze.GOAL) < math.dist(maze.START, maze.GOAL)
    assert maze.crosses_wall(maze.TRAP, maze.GOAL)  # the goal is behind the wall
    assert maze.crosses_wall(maze.START, maze.GOAL)  # and not in sight from the start
    positions, total, done = play(towards_goal)
    x, y = positions[-1]
    assert not done and y == pytest.approx(maze.TRAP[1], abs=1e-5) and x < 7.0
    assert math.dist((x, y), maze.GOAL) < math.dist(maze.START, maze.GOAL)  # return > 0
    assert 0.0 < total < maze.SUCCESS_RETURN


def test_episodes_are_deterministic_and_do_not_depend_on_the_seed() -> None:
    actions = np.random.default_rng(3).uniform(-1, 1, (maze.HORIZON, 2)).astype(np.float32)
    runs = []
    for seed in (0, 0, 12345):
        env = maze.HardMazeEnv()
        trace = [env.reset(seed=seed)[0]]
        trace += [env.step(a)[0] for a in actions]
        runs.append(np.array(trace))
    np.testing.assert_array_equal(runs[0], runs[1])
    np.testing.assert_array_equal(runs[0], runs[2])


def drawn(rgb: np.ndarray, x: float, y: float) -> tuple[int, int, int]:
    """The colour of a frame at world point (x, y)."""
    column, row = maze._pixel(x, y)
    return tuple(int(c) for c in rgb[row, column])


def test_render_draws_the_walls_the_goal_and_the_agent_where_it_is() -> None:
    env = maze.HardMazeEnv("rgb_array")
    env.reset(seed=0)
    first = env.render()
    assert first.shape == (160, 160, 3) and first.dtype == np.uint8
    assert drawn(first, 3.0, maze.TRAP[1]) == (0, 0, 0)  # the wall under the goal
    assert drawn(first, 8.5, maze.TRAP[1]) == (255, 255, 255)  # the gap to its right
    assert drawn(first, *maze.GOAL) == (170, 230, 170)
    assert drawn(first, *maze.START) == (220, 30, 30)  # the agent, at the start
    for _ in range(10):
        env.step(np.array((1.0, 1.0), np.float32))  # up-right, sliding under the wall
    later = env.render()
    assert drawn(later, env.x, env.y) == (220, 30, 30)
    assert drawn(later, *maze.START) == (150, 150, 150)  # the start, left behind
    assert (later[..., 2] > later[..., 0] + 60).any()  # the blue path between them
    assert maze.HardMazeEnv().render() is None  # made without a render mode: nothing drawn
    with pytest.raises(ValueError, match="renders rgb_array frames only, not 'human'"):
        maze.HardMazeEnv("human")


def test_rendering_leaves_an_episode_as_it_was() -> None:
    actions = np.random.default_rng(5).uniform(-1, 1, (maze.HORIZON, 2)).astype(np.float32)
    traces = []
    for mode in (None, "rgb_array"):
        env = gym.make(maze.ENV_ID, render_mode=mode)
        trace = [env.reset(seed=0)[0]]
        for action in actions:
            trace.append(env.step(action)[0])
            env.render()
        traces.append(np.array(trace))
    np.testing.assert_array_equal(traces[0], traces[1])


def test_observations_lie_in_the_observation_space() -> None:
    env = maze.HardMazeEnv()
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(1)
    for _ in range(maze.HORIZON):
        assert obs.dtype == np.float32 and env.observation_space.contains(obs)
        obs, *_ = env.step(rng.uniform(-1, 1, 2).astype(np.float32))


def test_registered_id_works_through_gym_make_env_and_a_config() -> None:
    wrapped = gym.make(maze.ENV_ID)
    assert wrapped.spec.max_episode_steps == maze.HORIZON
    env = make_env(maze.ENV_ID)
    assert isinstance(env, GymEnv) and not env.discrete
    assert env.observation_shape == (7,) and env.num_actions == 2
    config = load_config("maze-nsr-es-knn")
    assert config.env.id == maze.ENV_ID
    from_config = env_from_config(config)
    np.testing.assert_array_equal(from_config.reset(0), env.reset(0))


@pytest.mark.process  # a fresh interpreter
def test_a_fresh_process_can_make_the_env_without_importing_the_maze() -> None:
    code = (
        "from common.episodes.envs import make_env; "
        "print(make_env('nsres/HardMaze-v0').num_actions)"
    )
    root = Path(__file__).resolve().parents[2]
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=root, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "2"


def test_auto_bc_is_the_final_position_and_it_travels_over_the_wire() -> None:
    config = load_config("maze-es", {"novelty.bc": "auto", "run.generations": 1})
    evaluator = Evaluator(config, None)
    assert isinstance(evaluator.recorder, EnvBehaviour)
    theta = initial_thetas(config, evaluator.policy)[0]
    result = evaluator.evaluate(theta, Task(0, 77, 1, 5), config.strategy.sigma)
    assert result.bc.dtype == np.float32 and result.bc.shape == (2,)
    np.testing.assert_array_equal(result.bc, evaluator.env.behaviour())
    np.testing.assert_array_equal(unpack_bc(pack_bc(result.bc)), result.bc)
    archive = Archive()
    assert archive.add(0, result.bc) and archive.add(1, result.bc + 1)


def test_the_trajectory_bc_reads_the_position_after_evenly_spaced_steps() -> None:
    env = make_env("nsres/HardMaze-v0")
    recorder = make_recorder(BCKind.ENV_TRAJECTORY, env, maze.HORIZON, 10)
    obs = env.reset(0)
    recorder.reset(env, obs)
    np.testing.assert_array_equal(recorder.result(), np.tile(maze.START, 10).astype(np.float32))
    seen = []
    for step in range(1, maze.HORIZON + 1):
        env.step(np.array([1.0, 0.25], np.float32))
        recorder.step(env, obs)
        if step % 6 == 0:
            seen.append(env.behaviour())
    bc = recorder.result()
    assert bc.dtype == np.float32 and bc.shape == (20,)
    np.testing.assert_array_equal(bc, np.concatenate(seen))


def test_a_trajectory_that_ends_early_holds_its_last_position() -> None:
    env = make_env("nsres/HardMaze-v0")
    recorder = make_recorder(BCKind.ENV_TRAJECTORY, env, 60, 4)  # after steps 15, 30, 45, 60
    recorder.reset(env, env.reset(0))
    for _ in range(20):
        env.step(np.array([0.5, 0.5], np.float32))
        recorder.step(env, None)
    at_15 = recorder.samples[0].copy()
    bc = recorder.result().reshape(4, 2)
    np.testing.assert_array_equal(bc[0], at_15)
    np.testing.assert_array_equal(bc[1:], np.tile(env.behaviour(), (3, 1)))
    with pytest.raises(ValueError, match="trajectory_points = 61 must lie in"):
        make_recorder(BCKind.ENV_TRAJECTORY, env, 60, 61)


def test_a_trajectory_run_plays_end_to_end_with_a_20_dimensional_bc() -> None:
    config = load_config("maze-ns-es-lid", {"novelty.bc": "env-trajectory", "run.generations": 2})
    archive = Archive()
    run_local(config, archive=archive)
    assert {bc.shape for bc in archive.bcs} == {(20,)}
    assert len(archive) == config.strategy.meta_population + 2


def test_env_behaviour_needs_an_env_that_has_one() -> None:
    with pytest.raises(ValueError, match="behaviour"):
        make_recorder(BCKind.ENV_BEHAVIOUR, make_env("CartPole-v1"), 10)


def test_coverage_counts_distinct_grid_cells() -> None:
    points = np.array([[0.1, 0.1], [0.9, 0.9], [5.5, 5.5], [10.0, 10.0], [9.99, 9.99]])
    assert maze_analysis.coverage(points, cells=10) == pytest.approx(3 / 100)
    assert maze_analysis.coverage(points, cells=2) == pytest.approx(2 / 4)
    assert maze_analysis.coverage(np.zeros((0, 2))) == 0.0


def test_spread_is_the_mean_pairwise_distance() -> None:
    assert maze_analysis.spread(np.array([[0.0, 0.0], [3.0, 4.0]])) == pytest.approx(5.0)
    square = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    assert maze_analysis.spread(square) == pytest.approx((4 * 1.0 + 2 * math.sqrt(2)) / 6)
    assert maze_analysis.spread(np.array([[2.0, 2.0]])) == 0.0


def test_presets_differ_only_in_algorithm_and_novelty() -> None:
    configs = {name: load_config(name).to_dict() for name in ARMS}
    for name, (algorithm, kind) in ARMS.items():
        assert configs[name]["strategy"]["algorithm"] == algorithm
        assert configs[name]["novelty"]["kind"] == kind

    def task(data: dict) -> dict:
        data = {**data, "preset": ""}
        data["strategy"] = {**data["strategy"], "algorithm": ""}
        data["novelty"] = {**data["novelty"], "kind": ""}
        return data

    first = task(configs["maze-es"])
    assert all(task(data) == first for data in configs.values())


def test_a_tiny_run_end_to_end(tmp_path) -> None:
    config = load_config(
        "maze-nsr-es-knn", {"run.generations": 3, "strategy.population": 6, "run.seed": 1}
    )
    files = RunFiles(tmp_path / "maze-tiny")
    files.create(config)
    archive = Archive(files.archive_dir)
    state = run_local(config, lambda _, row: files.append_metrics(row), archive)
    archive.close()
    assert state.generation == 3
    points = maze_analysis.archive_points(files.root)
    assert points.shape == (config.strategy.meta_population + 3, 2)
    summary = maze_analysis.summarise_run(files.root)
    assert summary.generations == 3 and summary.seed == 1
    assert 0.0 < summary.coverage <= 1.0 and summary.spread >= 0.0
    assert summary.success == (summary.first_success is not None)
    draw({"NSR-ES (KNN)": [points], "again": [points, points[:2]]}, tmp_path / "m.png")
    assert (tmp_path / "m.png").stat().st_size > 1000


def test_coverage_and_spread_count_one_final_position_per_bc_whatever_the_bc(tmp_path) -> None:
    """A trajectory BC's 10 positions were all counted, so its arms' coverage (0.68) was not
    comparable with the final-position arms' (0.26): the committed table said so until
    the points became the final position of each BC (0.21)."""
    config = load_config(
        "maze-ns-es-knn",
        {"novelty.bc": "env-trajectory", "run.generations": 2, "strategy.population": 6},
    )
    files = RunFiles(tmp_path / "traj")
    files.create(config)
    archive = Archive(files.archive_dir)
    run_local(config, lambda _, row: files.append_metrics(row), archive)
    bcs = [np.asarray(bc, np.float64) for bc in archive.bcs]
    archive.close()
    points = maze_analysis.archive_points(files.root)
    assert [bc.shape for bc in bcs] == [(20,)] * 5 and points.shape == (5, 2)
    np.testing.assert_array_equal(points, [bc.reshape(10, 2)[-1] for bc in bcs])
    summary = maze_analysis.summarise_run(files.root)
    assert summary.coverage == maze_analysis.coverage(points)
    assert summary.final_distance == pytest.approx(math.dist(points[-1], maze.GOAL))


def test_benchmark_reports_steps_per_second() -> None:
    raw = benchmark(20_000)
    wrapped = benchmark(20_000, wrapped=True)
    print(f"maze env: {raw:,.0f} steps/s alone, {wrapped:,.0f} through gym.make and GymEnv")
    assert raw > 0 and wrapped > 0


def test_summarise_arm_on_hand_made_runs() -> None:
    def run(seed: int, first: int | None, cover: float, spread: float) -> maze_analysis.RunSummary:
        return maze_analysis.RunSummary(
            f"r{seed}", seed, 60, first is not None, first, 1.0, cover, spread
        )

    row = maze_analysis.summarise_arm(
        [run(2, 30, 0.2, 5.0), run(0, None, 0.1, 3.0), run(1, 10, 0.3, 4.0)]
    )
    assert row["successes"] == 2 and row["success_rate"] == pytest.approx(2 / 3)
    assert row["median_generations"] == 20.0 and row["generations_to_goal"] == [10, 30]
    assert row["coverage_mean"] == pytest.approx(0.2) and row["coverage_sd"] == pytest.approx(0.1)
    assert row["spread_mean"] == pytest.approx(4.0) and row["seeds"] == [0, 1, 2]
    assert math.isnan(maze_analysis.summarise_arm([run(0, None, 0.1, 3.0)])["median_generations"])
