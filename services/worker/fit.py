"""Whether this worker takes a run its spec describes: the spec comes from the bus, so a
worker checks what it would have to build before it builds it.

A spec is refused, with one line naming the reason, when its config does not load, when its
env would make the worker import a module (``module:Env``) and ``--allow-entry-points`` was
not given, when its env is not one this worker knows, or when its noise table and θ need
more memory than this worker allows (``--max-noise-table``) or the machine has free. A
following worker then goes on serving other runs.
"""

from __future__ import annotations

from common import wire
from common.config import Config, ConfigError
from services.worker.process import available_mb

__all__ = ["MEMORY_FACTOR", "refusal"]

MEMORY_FACTOR = 6
"""Copies of θ a worker holds at once (the job's θ, the perturbed θ, the policy's views and
its portable twin), for the memory a run needs."""


def refusal(spec: wire.Spec, max_noise_table: int, allow_entry_points: bool = False) -> str | None:
    """Why this worker will not serve the run of spec, or None if it will."""
    try:
        config = Config.from_dict(spec.config)
    except ConfigError as err:
        return f"its config does not load: {err}"
    env_id = config.env.id
    if ":" in env_id and not allow_entry_points:
        return (
            f"env.id {env_id!r} names a module to import; a worker imports none unless"
            " started with --allow-entry-points"
        )
    if not allow_entry_points and not _known_env(env_id):
        return f"env.id {env_id!r} is neither an ALE game nor a registered gymnasium id"
    table = config.strategy.noise_table_size
    if table > max_noise_table:
        return (
            f"its noise table of {table:,} floats is above this worker's --max-noise-table"
            f" {max_noise_table:,}"
        )
    need_mb = 4 * (table + MEMORY_FACTOR * spec.num_params) / 2**20
    free_mb = available_mb()
    if free_mb is not None and need_mb > free_mb:
        return f"it needs about {need_mb:,.0f} MB and this machine has {free_mb:,.0f} MB free"
    return None


def _known_env(env_id: str) -> bool:
    """Whether env_id is an ALE game or an id in gymnasium's registry (nsres' included)."""
    import gymnasium as gym

    import common.episodes.maze  # noqa: F401 - registers nsres/HardMaze-v0
    from common.episodes.envs import atari_game

    return atari_game(env_id) is not None or env_id in gym.registry
