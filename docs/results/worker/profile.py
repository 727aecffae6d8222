"""One worker step, part by part, side by side in one run (docs/performance.md, "The worker:
fp16 fc and fused preprocessing").

Interleaved rounds of CPU-time blocks (process time), as ``nsres bench`` times the worker: ALE
alone (random actions, frame skip 4, the per-frame game-over check), the worker's env alone
with OpenCV's resize (the worker's) and with ``AreaResize`` (an exact vectorised INTER_AREA,
tried and reverted), each resize alone on recorded pooled screens, the fast forward pass
alone on recorded observations, and the whole worker path (``Evaluator.evaluate`` on
paper-settings Frostbite tasks) with either resize, on the same task list. It prints the best
and the median round of each block in µs a step, the ratios to ALE alone, and the share of
worker steps whose argmax fell back to the torch module. ``--paired N`` instead plays N tasks
on both worker paths in turn (alternating which goes first), checks that their results are
equal, and prints the median ratio of their CPU times.

    python docs/results/worker/profile.py [--rounds 7] [--seconds 2] [--paired 0]
"""

from __future__ import annotations

import argparse
import math
import os
import time
from collections.abc import Callable, Iterator

import ale_py
import cv2
import numpy as np
import torch

from common.algorithm.noise import NoiseTable
from common.algorithm.tasks import Task
from common.config import load_config
from common.episodes.envs import AtariEnv
from common.episodes.fast_policy import AtariForward
from common.episodes.rollout import Evaluator, env_from_config
from common.episodes.setup import initial_thetas, reference_batch


def area_weights(source: int, target: int) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's INTER_AREA table of one axis (``computeResizeAreaTab``), one row per output.

    Row d holds the source indices and float32 weights of output d in OpenCV's order, padded
    at the end with weight 0 (a product 0 that adds exactly nothing).
    """
    scale = source / target
    rows: list[list[tuple[int, np.float32]]] = []
    for d in range(target):
        start, stop = d * scale, d * scale + scale
        cell = min(scale, source - start)
        first = min(math.ceil(start), min(math.floor(stop), source - 1))
        last = min(math.floor(stop), source - 1)
        row = []
        if first - start > 1e-3:
            row.append((first - 1, np.float32((first - start) / cell)))
        row += [(s, np.float32(1.0 / cell)) for s in range(first, last)]
        if stop - last > 1e-3:
            row.append((last, np.float32(min(min(stop - last, 1.0), cell) / cell)))
        rows.append(row)
    width = max(len(row) for row in rows)
    index = np.zeros((target, width), np.intp)
    weight = np.zeros((target, width), np.float32)
    for d, row in enumerate(rows):
        for k, (s, w) in enumerate(row):
            index[d, k], weight[d, k] = s, w
        index[d, len(row) :] = row[-1][0]
    return index, weight


class AreaResize:
    """``cv2.resize(frame, (size, size), interpolation=cv2.INTER_AREA)`` of uint8 frames, bit
    for bit, into a buffer of the caller's.

    OpenCV's non-integer area resize (``ResizeArea_Invoker``) sums each source row's weighted
    pixels per output column in float32, term by term (``buf``), then each output row's
    weighted ``buf`` rows, term by term, and rounds half to even. The same float32 products
    and sums in the same order, for all pixels at once: the horizontal pass gathers rows of
    the transposed frame (term-major), the vertical pass gathers rows of ``buf``. On
    construction it checks itself against cv2.resize on random and few-valued frames; if
    they ever differ (another OpenCV), ``exact`` is False and calls go to cv2.resize.
    (Tried in common/episodes/envs.py and reverted: not faster in the worker loop; kept here so the
    comparison can be re-run.)
    """

    def __init__(self, height: int, width: int, size: int = 84) -> None:
        self.shape, self.size = (height, width), size
        x_index, x_weight = area_weights(width, size)
        y_index, y_weight = area_weights(height, size)
        self._x_index = np.ascontiguousarray(x_index.T).ravel()  # term-major
        self._y_index = np.ascontiguousarray(y_index.T).ravel()
        x_terms, y_terms = x_index.shape[1], y_index.shape[1]
        self._x_weight = np.repeat(x_weight.T.reshape(-1, 1), height, axis=1)
        self._y_weight = np.repeat(y_weight.T.reshape(-1, 1), size, axis=1)
        self._transposed = np.empty((width, height), np.uint8)
        self._columns = np.empty((x_terms * size, height), np.uint8)
        self._products = np.empty((x_terms * size, height), np.float32)
        self._row_sums_t = np.empty((size, height), np.float32)
        self._row_sums = np.empty((height, size), np.float32)
        self._rows = np.empty((y_terms * size, size), np.float32)
        self._sums = np.empty((size, size), np.float32)
        self.exact = self._agrees_with_opencv()

    def _reference(self, frame: np.ndarray) -> np.ndarray:
        """OpenCV's own INTER_AREA resize."""
        return cv2.resize(frame, (self.size, self.size), interpolation=cv2.INTER_AREA)

    def _agrees_with_opencv(self) -> bool:
        """Whether this resize gives cv2.resize's bytes on random and few-valued frames."""
        rng = np.random.default_rng(0)
        out = np.empty((self.size, self.size), np.uint8)
        for trial in range(8):
            high = 256 if trial % 2 else 4
            frame = (rng.integers(0, high, self.shape) * (255 // (high - 1))).astype(np.uint8)
            if not np.array_equal(self._compute(frame, out), self._reference(frame)):
                return False
        return True

    def _compute(self, frame: np.ndarray, out: np.ndarray) -> np.ndarray:
        """OpenCV's float32 passes: weighted column terms, then weighted row terms, rounded."""
        size = self.size
        cv2.transpose(frame, self._transposed)
        np.take(self._transposed, self._x_index, axis=0, out=self._columns)
        np.copyto(self._products, self._columns, casting="unsafe")
        cv2.multiply(self._products, self._x_weight, self._products)
        _sum_terms(self._products.reshape(-1, size, frame.shape[0]), self._row_sums_t)
        cv2.transpose(self._row_sums_t, self._row_sums)
        np.take(self._row_sums, self._y_index, axis=0, out=self._rows)
        cv2.multiply(self._rows, self._y_weight, self._rows)
        _sum_terms(self._rows.reshape(-1, size, size), self._sums)
        np.rint(self._sums, out=self._sums)
        np.copyto(out, self._sums, casting="unsafe")
        return out

    def __call__(self, frame: np.ndarray, out: np.ndarray) -> np.ndarray:
        """The INTER_AREA resize of a (height, width) uint8 frame, written into out."""
        if not self.exact:
            out[...] = self._reference(frame)
            return out
        return self._compute(frame, out)


def _sum_terms(terms: np.ndarray, out: np.ndarray) -> None:
    """out = ((terms[0] + terms[1]) + terms[2]) + …, in float32, in that order."""
    if len(terms) == 1:
        np.copyto(out, terms[0])
        return
    cv2.add(terms[0], terms[1], out)
    for term in terms[2:]:
        cv2.add(out, term, out)


class AreaEnv(AtariEnv):
    """The worker's env with ``AreaResize`` in place of cv2.resize (the same observations)."""

    def __init__(self, *args: object) -> None:
        super().__init__(*args)  # type: ignore[arg-type]
        self._area = AreaResize(*self._pooled.shape)
        self._small = np.empty((84, 84), np.uint8)

    def _resize(self, frame: np.ndarray) -> np.ndarray:
        """The INTER_AREA resize through AreaResize, into a buffer of this env's."""
        return self._area(frame, self._small)


def area_env(config) -> AreaEnv:
    """An AreaEnv with the config's env settings."""
    env = config.env
    return AreaEnv("frostbite", env.frame_skip, env.noop_max, env.sticky_actions, env.fire_reset)


def timed(block: Callable[[], int], seconds: float) -> int:
    """Run block until seconds of process time have passed; the agent steps it took."""
    steps, start = 0, time.process_time()
    while time.process_time() - start < seconds:
        steps += block()
    return steps


def emulator_block(rng: np.random.Generator) -> Callable[[], int]:
    """ALE alone, as the bench's reference: one agent step of random actions per call."""
    ale_py.ALEInterface.setLoggerMode(ale_py.LoggerMode.Error)
    ale = ale_py.ALEInterface()
    ale.setFloat("repeat_action_probability", 0.0)
    ale.setInt("frame_skip", 1)
    ale.loadROM(ale_py.roms.get_rom_path("frostbite"))
    actions = ale.getMinimalActionSet()

    def step() -> int:
        action = actions[int(rng.integers(len(actions)))]
        for _ in range(4):
            ale.act(action)
            if ale.game_over():
                ale.reset_game()
                break
        return 1

    return step


def env_block(env: AtariEnv, rng: np.random.Generator) -> Callable[[], int]:
    """The worker's env alone (ALE, preprocessing, RAM) with random actions."""

    def step() -> int:
        if env.step(int(rng.integers(env.num_actions)))[2]:
            env.reset(int(rng.integers(2**31)))
        return 1

    return step


def pooled_screens(env: AtariEnv, count: int, rng: np.random.Generator) -> list[np.ndarray]:
    """count pooled (max of two) screens of random play, as the resize sees them."""
    env.reset(0)
    screens = []
    while len(screens) < count:
        if env.step(int(rng.integers(env.num_actions)))[2]:
            env.reset(len(screens))
        screens.append(env._pooled.copy())
    return screens


def check_area(area: AreaResize, screens: list[np.ndarray]) -> None:
    """AreaResize gives cv2.resize's bytes on real, random and tie-heavy frames (or raises)."""
    rng = np.random.default_rng(5)
    frames = list(screens) + [rng.integers(0, 256, (210, 160), dtype=np.uint8) for _ in range(40)]
    frames += [(rng.integers(0, 3, (210, 160)) * 85).astype(np.uint8) for _ in range(40)]
    out = np.empty((84, 84), np.uint8)
    for frame in frames:
        expected = cv2.resize(frame, (84, 84), interpolation=cv2.INTER_AREA)
        if not np.array_equal(area(frame, out), expected):
            raise AssertionError("AreaResize differs from cv2.resize")
    print(f"AreaResize: cv2.resize's bytes on {len(frames)} frames ({len(screens)} real)")


def resize_block(resize: Callable[[np.ndarray], object], screens: list) -> Callable[[], int]:
    """One resize of each recorded screen per call."""

    def run() -> int:
        for screen in screens:
            resize(screen)
        return len(screens)

    return run


def network_block(forward: AtariForward, stacks: np.ndarray) -> Callable[[], int]:
    """The fast forward pass alone (fixed θ, no emulator) on recorded observations."""

    def run() -> int:
        forward.reset(stacks[0])
        for stack in stacks[1:]:
            forward.step(stack)
            forward.act()
        return len(stacks) - 1

    return run


def worker_block(
    evaluator: Evaluator, theta: np.ndarray, tasks: list[Task], counts: dict[str, int]
) -> Callable[[], int]:
    """Whole episodes of the worker path, cycling through a fixed task list."""
    state = {"next": 0}

    def run() -> int:
        task = tasks[state["next"] % len(tasks)]
        state["next"] += 1
        length = evaluator.evaluate(theta, task, 0.02).length
        counts["steps"] += length
        return length

    return run


def paper_tasks(noise: NoiseTable, size: int, count: int) -> Iterator[Task]:
    """Mirrored task pairs of a paper-settings generation (random noise indices and seeds)."""
    rng = np.random.default_rng(0)
    for pair in range(count // 2):
        index, seed = noise.sample_index(rng, size), int(rng.integers(2**63))
        yield Task(2 * pair, index, +1, seed)
        yield Task(2 * pair + 1, index, -1, seed)


def recorded_stacks(env: AtariEnv, count: int, rng: np.random.Generator) -> np.ndarray:
    """count consecutive observations of random play (new episodes as they end)."""
    stacks = [env.reset(0).copy()]
    while len(stacks) < count:
        obs, _, done = env.step(int(rng.integers(env.num_actions)))
        stacks.append((env.reset(len(stacks)) if done else obs).copy())
    return np.array(stacks)


def blocks(
    counts: dict[str, int],
) -> tuple[dict[str, Callable[[], int]], list[Evaluator], np.ndarray, NoiseTable]:
    """Every block of the profile; the two evaluators, θ and the noise table."""
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    config = load_config("frostbite-lid", {"strategy.noise_table_size": 4_000_000})
    ref = reference_batch(config)
    noise = NoiseTable(config.strategy.noise_seed, config.strategy.noise_table_size)
    before, after = Evaluator(config, ref, noise), Evaluator(config, ref, noise)
    after.env = area_env(config)
    theta = initial_thetas(config, after.policy)[0]
    tasks = list(paper_tasks(noise, theta.size, 80))
    env_before, env_after = env_from_config(config), area_env(config)
    screens = pooled_screens(env_from_config(config), 200, np.random.default_rng(4))
    out = np.empty((84, 84), np.uint8)
    forward = AtariForward(after.policy)
    stacks = recorded_stacks(env_from_config(config), 500, np.random.default_rng(3))
    after.policy.load(theta)
    forward.load()
    area = AreaResize(210, 160)
    check_area(area, screens)
    return (
        {
            "ALE alone": emulator_block(np.random.default_rng(1)),
            "env, cv2.resize": env_block(env_before, np.random.default_rng(2)),
            "env, AreaResize": env_block(env_after, np.random.default_rng(2)),
            "cv2.resize alone": resize_block(
                lambda s: cv2.resize(s, (84, 84), interpolation=cv2.INTER_AREA), screens
            ),
            "AreaResize alone": resize_block(lambda s: area(s, out), screens),
            "forward pass alone": network_block(forward, stacks),
            "worker, cv2.resize": worker_block(before, theta, tasks, counts),
            "worker, AreaResize": worker_block(after, theta, tasks, counts),
        },
        [before, after],
        theta,
        noise,
    )


def paired(evaluators: list[Evaluator], theta: np.ndarray, tasks: list[Task]) -> None:
    """Each task on both worker paths in turn: equal results, and their CPU-time ratios."""
    ratios, total = [], [0.0, 0.0]
    for i, task in enumerate(tasks):
        times, results = [0.0, 0.0], [None, None]
        for which in (0, 1) if i % 2 else (1, 0):
            start = time.process_time()
            results[which] = evaluators[which].evaluate(theta, task, 0.02)  # type: ignore[call-overload]
            times[which] = time.process_time() - start
        first, second = results
        assert first.episode_return == second.episode_return and first.length == second.length
        assert np.array_equal(first.bc, second.bc)
        ratios.append(times[1] / times[0])
        total = [total[0] + times[0], total[1] + times[1]]
    low, mid, high = np.percentile(ratios, [25, 50, 75])
    print(
        f"{len(tasks)} tasks, equal results; CPU s cv2.resize {total[0]:.2f}, AreaResize"
        f" {total[1]:.2f}; AreaResize / cv2.resize per task: median {mid:.4f}"
        f" (quartiles {low:.4f}, {high:.4f})"
    )


def main() -> None:
    """Run the interleaved rounds and print µs a step (best and median round) and ratios."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--seconds", type=float, default=2.0)
    parser.add_argument("--paired", type=int, default=0, help="tasks of the paired comparison")
    args = parser.parse_args()
    counts = {"steps": 0}
    parts, evaluators, theta, noise = blocks(counts)
    print(f"load average before: {os.getloadavg()}")
    if args.paired:
        paired(evaluators, theta, list(paper_tasks(noise, theta.size, args.paired)))
        print(f"load average after: {os.getloadavg()}")
        return
    rounds: dict[str, list[float]] = {name: [] for name in parts}
    for _ in range(args.rounds):
        for name, block in parts.items():
            start = time.process_time()
            steps = timed(block, args.seconds)
            rounds[name].append(1e6 * (time.process_time() - start) / steps)
    print(f"load average after: {os.getloadavg()}")
    best = {name: min(times) for name, times in rounds.items()}
    median = {name: float(np.median(times)) for name, times in rounds.items()}
    ale_best, ale_median = best["ALE alone"], median["ALE alone"]
    print(f"{'block':22s} {'best µs':>8s} {'median µs':>10s} {'ALE/x best':>11s} {'median':>7s}")
    for name in parts:
        print(
            f"{name:22s} {best[name]:8.1f} {median[name]:10.1f}"
            f" {ale_best / best[name]:11.3f} {ale_median / median[name]:7.3f}"
        )
    fallbacks = sum(e.forward.fallbacks for e in evaluators if e.forward is not None)
    share = fallbacks / max(1, counts["steps"])
    print(
        f"argmax fallbacks to the torch module: {fallbacks} of {counts['steps']} steps"
        f" ({share:.2%})"
    )


if __name__ == "__main__":
    main()
