"""A deceptive point-agent maze after Lehman & Stanley's "hard maze" (2011), in plain Python.

The world is the square [0, 10]², walled all round. The agent starts at the bottom left and
the goal sits at the top left, behind one wall that reaches in from the left border and
stops 3 short of the right one (``WALLS``). The dead end under that wall (``TRAP``) is 3.25
from the goal in a straight line, against the start's 8.25, so following the distance to
the goal leads into it; the way round first moves away from the goal, to the gap on the
right, as in Lehman & Stanley's hard maze (whose walls are more numerous and diagonal).

* Actions: a Box(2) in [-1, 1], the velocity (vx, vy) in units of ``MAX_SPEED`` a step
  (nsres' MLP gives tanh outputs). Motion is axis by axis, so an agent pushed against a
  wall slides along it and never crosses one (it stops ``EPS`` short).
* Observations (7 float32): the position scaled to [-1, 1]; four axis-aligned
  rangefinders (east, north, west, south) scaled by the world's size, in the spirit of the
  original's rangefinders; and the time, t / ``HORIZON`` scaled to [-1, 1].
* Reward: the progress towards the goal each step, d(t−1) − d(t). An episode's return is
  therefore d(start) − d(final), the original's "minus the final distance" up to a constant,
  without the env having to know where the rollout's timestep limit falls.
* The episode ends on reaching the goal (within ``GOAL_RADIUS``); gymnasium's TimeLimit
  truncates at ``HORIZON`` steps. The start is fixed, so an episode is a function of the
  policy alone (the seed is accepted and ignored).
* BC: ``behaviour()`` is the final (x, y), float32, as in Lehman & Stanley; nsres picks it up
  as ``novelty.bc = "env-behaviour"`` (``auto`` chooses it for any env that offers one).
* Rendering: made with ``render_mode="rgb_array"``, ``render()`` draws the maze, the goal and
  the path so far (``frame``, ``PIXELS`` a unit), which ``nsres replay`` records. It reads the
  state only, so an episode is the same with or without it.

``register()`` makes ``gym.make("nsres/HardMaze-v0")`` work, with ``SUCCESS_RETURN`` (7.25,
the goal reached) as its ``reward_threshold``, which ``nsres report`` counts runs reaching;
importing this module calls it,
and ``common.episodes.envs.GymEnv`` imports this module before every ``gym.make``, so the id
works in every process that builds an env (master, workers, ``run_local``).

Speed (``benchmark``, random actions, one core of the 2-vCPU Xeon KVM guest while a 2-worker
Atari run and other tests shared the machine, load average 3–7): the env alone ≈ 270,000
steps/s; through ``gym.make`` and ``GymEnv`` ≈ 145,000 steps/s. A whole rollout step costs
≈ 45–65 µs, ~32 of them the torch MLP's forward pass.

Reading a maze run's archive and scoring its exploration is ``common.analysis.maze``; its
figure is ``services.experiments.maze_figure``; the speed above is ``services.bench.maze``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

__all__ = [
    "ENV_ID",
    "GOAL",
    "GOAL_RADIUS",
    "HORIZON",
    "SIZE",
    "START",
    "SUCCESS_RETURN",
    "TRAP",
    "WALLS",
    "HardMazeEnv",
    "crosses_wall",
    "frame",
    "register",
]

ENV_ID = "nsres/HardMaze-v0"
SIZE = 10.0
"""The world is [0, SIZE]²."""
START = (1.0, 1.0)
GOAL = (1.0, 9.25)
GOAL_RADIUS = 1.0
"""Reaching within this distance of GOAL ends the episode (success)."""
SUCCESS_RETURN = math.dist(START, GOAL) - GOAL_RADIUS
"""An evaluation return ≥ this (7.25) means the episode ended at the goal (return = d0 −
d_final); it is the env's gymnasium ``reward_threshold``, which ``nsres report`` counts."""
TRAP = (GOAL[0], 6.0)
"""The dead end's point nearest the goal: right under it, through the wall, 3.25 away."""
MAX_SPEED = 0.4
"""Largest move along each axis in one step (an action of ±1)."""
HORIZON = 60
"""Steps of an episode (gymnasium's TimeLimit, and the scale of the time input); the
hand-made route of the tests (up-right under the wall, up-left above it) takes 29."""
EPS = 1e-6
"""A move that would cross a wall stops this far short of it."""
PIXELS = 16
"""Pixels a unit of the world in ``render()``'s frames (160 × 160, as wide as an Atari screen)."""
RENDER_FPS = 10
"""Frames a second of a replay: a 60-step episode lasts 6 s."""

Segment = tuple[tuple[float, float], tuple[float, float]]
WALLS: tuple[Segment, ...] = (
    ((0.0, 0.0), (SIZE, 0.0)),
    ((SIZE, 0.0), (SIZE, SIZE)),
    ((SIZE, SIZE), (0.0, SIZE)),
    ((0.0, SIZE), (0.0, 0.0)),
    ((0.0, 6.0), (7.0, 6.0)),  # the trap's ceiling, right under the goal; the gap is on the right
)
"""Axis-aligned wall segments: the world's border and one wall from the left, 3 short of
the right border."""


def _split(walls: Iterable[Segment]) -> tuple[tuple, tuple]:
    """Horizontal walls as (y, x0, x1) and vertical ones as (x, y0, y1)."""
    horizontal, vertical = [], []
    for (x0, y0), (x1, y1) in walls:
        if y0 == y1:
            horizontal.append((y0, min(x0, x1), max(x0, x1)))
        elif x0 == x1:
            vertical.append((x0, min(y0, y1), max(y0, y1)))
        else:
            raise ValueError(f"wall {((x0, y0), (x1, y1))} is not axis-aligned")
    return tuple(horizontal), tuple(vertical)


HORIZONTAL, VERTICAL = _split(WALLS)


def _move(pos: float, other: float, delta: float, walls: tuple) -> float:
    """Move along one axis by delta, stopping EPS short of the first wall crossed."""
    target = pos + delta
    for at, lo, hi in walls:
        if lo <= other <= hi:
            if pos < at <= target:
                target = at - EPS
            elif target <= at < pos:
                target = at + EPS
    return target


def _ray(pos: float, other: float, direction: int, walls: tuple) -> float:
    """Distance to the nearest wall along one axis in direction ±1 (a rangefinder)."""
    best = 2.0 * SIZE
    for at, lo, hi in walls:
        if lo <= other <= hi:
            gap = (at - pos) * direction
            if 0.0 < gap < best:
                best = gap
    return best


def _distance(x: float, y: float) -> float:
    """Straight-line distance to the goal (the original's fitness is minus this, at the end)."""
    return math.hypot(x - GOAL[0], y - GOAL[1])


class HardMazeEnv(gym.Env):
    """The deceptive maze as a gymnasium env: a point agent, Box(2) velocity actions."""

    metadata: dict[str, Any] = {  # noqa: RUF012  (as gym.Env declares it)
        "render_modes": ["rgb_array"],
        "render_fps": RENDER_FPS,
    }

    def __init__(self, render_mode: str | None = None) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"{ENV_ID} renders rgb_array frames only, not {render_mode!r}")
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (7,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.x, self.y = START
        self.dist = _distance(*START)
        self.t = 0
        self.path: list[tuple[float, float]] = [START]
        """The positions since reset, kept only when rendering."""

    def _obs(self) -> np.ndarray:
        """Scaled position, four rangefinders (east, north, west, south), scaled time."""
        x, y, scale = self.x, self.y, 2.0 / SIZE
        return np.array(
            (
                x * scale - 1.0,
                y * scale - 1.0,
                _ray(x, y, 1, VERTICAL) / SIZE,
                _ray(y, x, 1, HORIZONTAL) / SIZE,
                _ray(x, y, -1, VERTICAL) / SIZE,
                _ray(y, x, -1, HORIZONTAL) / SIZE,
                min(1.0, 2.0 * self.t / HORIZON - 1.0),
            ),
            dtype=np.float32,
        )

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Back to the fixed start (the seed only seeds gymnasium's np_random)."""
        super().reset(seed=seed)
        self.x, self.y = START
        self.dist = _distance(*START)
        self.t = 0
        self.path = [START]
        return self._obs(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Move x then y (sliding along walls); reward = progress towards the goal."""
        vx = min(1.0, max(-1.0, float(action[0]))) * MAX_SPEED
        vy = min(1.0, max(-1.0, float(action[1]))) * MAX_SPEED
        self.x = _move(self.x, self.y, vx, VERTICAL)
        self.y = _move(self.y, self.x, vy, HORIZONTAL)
        self.t += 1
        if self.render_mode is not None:
            self.path.append((self.x, self.y))
        dist = _distance(self.x, self.y)
        reward, self.dist = self.dist - dist, dist
        return self._obs(), reward, dist <= GOAL_RADIUS, False, {}

    def behaviour(self) -> np.ndarray:
        """The BC of Lehman & Stanley's maze: the agent's (final) position (x, y)."""
        return np.array((self.x, self.y), dtype=np.float32)

    def render(self) -> np.ndarray | None:
        """The maze with the path so far, as an RGB frame; None unless made for rgb_array."""
        return frame(self.path) if self.render_mode == "rgb_array" else None


def _pixel(x: float, y: float) -> tuple[int, int]:
    """(column, row) of a world point in a frame, y up."""
    top = int(SIZE * PIXELS) - 1
    return min(top, round(x * PIXELS)), min(top, round((SIZE - y) * PIXELS))


def frame(path: Sequence[tuple[float, float]]) -> np.ndarray:
    """A frame (uint8, 160 × 160 × 3) of a path from the start: walls black, the goal's disc
    green, the path blue, the start grey and the agent, at the path's last point, red."""
    import cv2

    side = int(SIZE * PIXELS)
    rgb = np.full((side, side, 3), 255, np.uint8)
    cv2.circle(rgb, _pixel(*GOAL), round(GOAL_RADIUS * PIXELS), (170, 230, 170), -1)
    for a, b in WALLS:
        cv2.line(rgb, _pixel(*a), _pixel(*b), (0, 0, 0), 2)
    points = np.array([_pixel(x, y) for x, y in path], np.int32)
    cv2.polylines(rgb, [points], False, (40, 90, 220), 1, cv2.LINE_AA)
    cv2.circle(rgb, _pixel(*START), 3, (150, 150, 150), -1)
    cv2.circle(rgb, _pixel(*path[-1]), 3, (220, 30, 30), -1, cv2.LINE_AA)
    return rgb


def register() -> None:
    """Register ENV_ID with gymnasium (idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(
            ENV_ID,
            entry_point="common.episodes.maze:HardMazeEnv",
            max_episode_steps=HORIZON,
            reward_threshold=SUCCESS_RETURN,
        )


register()


def _cross(o: Sequence[float], a: Sequence[float], b: Sequence[float]) -> float:
    """z of (a − o) × (b − o)."""
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def crosses_wall(p: Sequence[float], q: Sequence[float], walls: Iterable[Segment] = WALLS) -> bool:
    """Whether segment pq touches any wall (orientation test; for tests and checks)."""
    for a, b in walls:
        d1, d2 = _cross(a, b, p), _cross(a, b, q)
        d3, d4 = _cross(p, q, a), _cross(p, q, b)
        if d1 * d2 <= 0 and d3 * d4 <= 0:
            lo_x, hi_x = min(a[0], b[0]), max(a[0], b[0])
            lo_y, hi_y = min(a[1], b[1]), max(a[1], b[1])
            box = max(p[0], q[0]) >= lo_x and min(p[0], q[0]) <= hi_x
            if box and max(p[1], q[1]) >= lo_y and min(p[1], q[1]) <= hi_y:
                return True
    return False
