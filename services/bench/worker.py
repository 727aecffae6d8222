"""Worker throughput: ``worker_vs_emulator`` and ``worker_vs_naive``.

Agent steps per CPU-second of the full worker path (``Evaluator.evaluate``: per-episode θ
load and VBN statistics, preprocessing, the certified fast forward pass, RAM capture, BC)
against ALE alone (same game and frame skip, random actions) and against the naive loop
(gymnasium AtariPreprocessing + FrameStackObservation, one torch forward pass of the same
network per step). They run in interleaved blocks, so a busy machine slows them alike,
beside two parts of the worker path timed alone (its env with the preprocessing; its forward
pass on recorded frames) and the VBN pass, which the notes weigh against the 0.6 goal.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from services.bench.report import BenchSettings, Figure, at_least

log = logging.getLogger("nsres.bench")

Block = Callable[[float, dict], int]
"""A timed loop: runs for that many CPU seconds on its state, returns agent steps."""


def _worker_setup() -> tuple[Any, Any, Any, np.ndarray, Iterator[Any]]:
    """Config, reference batch, evaluator, θ and a task stream of a paper-settings run."""
    import cv2
    import torch

    from common.algorithm.noise import NoiseTable
    from common.config import load_config
    from common.episodes.rollout import Evaluator, Task
    from common.episodes.setup import initial_thetas, reference_batch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    # The paper's Frostbite settings; a smaller noise table only saves generation time.
    config = load_config("frostbite-lid", {"strategy.noise_table_size": 4_000_000})
    ref = reference_batch(config)
    noise = NoiseTable(config.strategy.noise_seed, config.strategy.noise_table_size)
    evaluator = Evaluator(config, ref, noise)
    theta = initial_thetas(config, evaluator.policy)[0]
    rng = np.random.default_rng(0)

    def tasks() -> Iterator[Task]:
        for pair in range(10**9):
            index, seed = noise.sample_index(rng, theta.size), int(rng.integers(2**63))
            yield Task(2 * pair, index, +1, seed)
            yield Task(2 * pair + 1, index, -1, seed)

    return config, ref, evaluator, theta, tasks()


def _emulator_block(seconds: float, state: dict) -> int:
    """ALE alone: the same game and frame skip, random actions; returns agent steps."""
    ale, actions, rng = state["ale"], state["actions"], state["rng"]
    steps, start = 0, time.process_time()
    while time.process_time() - start < seconds:
        action = actions[int(rng.integers(len(actions)))]
        for _ in range(4):
            ale.act(action)
            if ale.game_over():
                ale.reset_game()
                break
        steps += 1
    return steps


def _naive_block(seconds: float, state: dict) -> int:
    """gymnasium preprocessing and frame stack, one torch forward pass per step."""
    env, policy = state["env"], state["policy"]
    steps, start = 0, time.process_time()
    while time.process_time() - start < seconds:
        action = policy.act(np.asarray(state["obs"]))
        state["obs"], _, terminated, truncated, _ = env.step(action)
        steps += 1
        if terminated or truncated:
            state["obs"], _ = env.reset(seed=steps)
    return steps


def _ours_block(seconds: float, state: dict) -> int:
    """The worker path, whole episodes: returns agent steps."""
    evaluator, theta, tasks = state["evaluator"], state["theta"], state["tasks"]
    sigma = state["sigma"]
    steps, start = 0, time.process_time()
    while time.process_time() - start < seconds:
        steps += evaluator.evaluate(theta, next(tasks), sigma).length
        state["episodes"] = state.get("episodes", 0) + 1
    return steps


def _env_block(seconds: float, state: dict) -> int:
    """The worker's env alone (ALE, the paper's preprocessing, RAM), random actions."""
    env, rng = state["env"], state["rng"]
    steps, start = 0, time.process_time()
    while time.process_time() - start < seconds:
        _, _, done = env.step(int(rng.integers(env.num_actions)))
        steps += 1
        if done:
            env.reset(steps)
    return steps


def _network_block(seconds: float, state: dict) -> int:
    """The fast forward pass alone (fixed θ, no emulator) on recorded observations."""
    forward, stacks = state["forward"], state["stacks"]
    steps, start = 0, time.process_time()
    while time.process_time() - start < seconds:
        forward.reset(stacks[0])
        for stack in stacks[1:]:
            forward.step(stack)
            forward.act()
        steps += len(stacks) - 1
    return steps


def _network_state(config: Any, ref: np.ndarray, theta: np.ndarray, rng: Any) -> dict:
    """A forward pass of its own with θ loaded, and 500 observations of random play."""
    from numpy.lib.stride_tricks import sliding_window_view

    from common.episodes.fast_policy import AtariForward
    from common.episodes.rollout import env_from_config, policy_from_config

    env = env_from_config(config)
    policy = policy_from_config(config, env, ref)
    policy.load(theta)
    forward = AtariForward(policy)
    forward.load()
    frames = list(env.reset(0))
    while len(frames) < 503:
        stack, _, done = env.step(int(rng.integers(env.num_actions)))
        frames.append(stack[-1].copy())
        if done:
            frames.extend(env.reset(len(frames)))
    stacks = np.ascontiguousarray(sliding_window_view(np.stack(frames), (4, 84, 84))[:, 0, 0])
    return {"forward": forward, "stacks": stacks}


def _vbn_pass_ms(evaluator: Any, theta: np.ndarray, tasks: Iterator, sigma: float) -> float:
    """CPU ms of one episode's θ ± σε load with its VBN statistics pass (median of 9)."""
    times = []
    for _ in range(9):
        perturbed = evaluator.perturbed(theta, next(tasks), sigma)
        start = time.process_time()
        evaluator.policy.load(perturbed)
        times.append(time.process_time() - start)
    return 1e3 * float(np.median(times))


def _blocks() -> tuple[dict[str, tuple[Block, dict]], dict]:
    """The interleaved loops with their state: emulator, ours, naive, env, network."""
    import ale_py
    import gymnasium as gym
    from gymnasium.wrappers import AtariPreprocessing, FrameStackObservation

    from common.episodes.policy import AtariNet, Policy
    from common.episodes.rollout import env_from_config

    config, ref, evaluator, theta, tasks = _worker_setup()
    ale_py.ALEInterface.setLoggerMode(ale_py.LoggerMode.Error)
    ale = ale_py.ALEInterface()
    ale.setFloat("repeat_action_probability", 0.0)
    ale.setInt("frame_skip", 1)
    ale.loadROM(ale_py.roms.get_rom_path("frostbite"))  # type: ignore[arg-type]
    gym.register_envs(ale_py)
    env = gym.make("ALE/Frostbite-v5", frameskip=1, repeat_action_probability=0.0)
    env = FrameStackObservation(AtariPreprocessing(env, noop_max=30, frame_skip=4), 4)
    policy = Policy(AtariNet(env.action_space.n), True, ref)  # type: ignore[attr-defined]
    policy.load(theta)
    obs, _ = env.reset(seed=0)
    ours = {"evaluator": evaluator, "theta": theta, "tasks": tasks, "sigma": config.strategy.sigma}
    blocks: dict[str, tuple[Block, dict]] = {
        "emulator": (
            _emulator_block,
            {"ale": ale, "actions": ale.getMinimalActionSet(), "rng": np.random.default_rng(1)},
        ),
        "ours": (_ours_block, ours),
        "naive": (_naive_block, {"env": env, "policy": policy, "obs": obs}),
        # the worker path's parts, for the notes: what the 0.6 goal leaves for the network
        "env": (_env_block, {"env": env_from_config(config), "rng": np.random.default_rng(2)}),
        "network": (_network_block, _network_state(config, ref, theta, np.random.default_rng(3))),
    }
    return blocks, ours


def _interleaved(
    settings: BenchSettings, blocks: dict[str, tuple[Block, dict]]
) -> tuple[dict[str, float], dict[str, int]]:
    """Steps per CPU-second of each loop, and its steps, over interleaved rounds of blocks."""
    steps = dict.fromkeys(blocks, 0)
    cpu = dict.fromkeys(blocks, 0.0)
    for _ in range(settings.worker_rounds):
        for name, (block, state) in blocks.items():
            start = time.process_time()
            steps[name] += block(settings.worker_block_s, state)
            cpu[name] += time.process_time() - start
    return {name: steps[name] / cpu[name] for name in blocks}, steps


def measure_worker(settings: BenchSettings) -> list[Figure]:
    """Worker steps/s against ALE alone and against the naive loop, interleaved."""
    blocks, ours = _blocks()
    rate, steps = _interleaved(settings, blocks)
    evaluator, theta, tasks = ours["evaluator"], ours["theta"], ours["tasks"]
    fallbacks = evaluator.forward.fallbacks if evaluator.forward is not None else 0
    log.info("worker: %s steps/s, %d certified-argmax fallbacks", rate, fallbacks)
    parts = {f"{name}_us": 1e6 / rate[name] for name in ("emulator", "env", "network", "ours")}
    parts["vbn_ms"] = _vbn_pass_ms(evaluator, theta, tasks, ours["sigma"])
    parts["episode_steps"] = steps["ours"] / max(1, ours.get("episodes", 0))
    emulator_goal, emulator_met = at_least(rate["ours"] / rate["emulator"], 0.6)
    naive_goal, naive_met = at_least(rate["ours"] / rate["naive"], 2.0)
    return [
        Figure(
            "worker_vs_emulator",
            rate["ours"],
            rate["emulator"],
            "steps/s",
            "ALE alone, random actions, frame skip 4",
            emulator_goal,
            emulator_met,
            parts,
        ),
        Figure(
            "worker_vs_naive",
            rate["ours"],
            rate["naive"],
            "steps/s",
            "gymnasium AtariPreprocessing + FrameStack + torch forward",
            naive_goal,
            naive_met,
        ),
    ]
