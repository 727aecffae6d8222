"""Experiment configuration: one frozen dataclass per concern, loaded from TOML plus overrides.

Presets live in ``configs/*.toml``; the CLI overrides single fields as ``section.field=value``.
The resolved config is a plain dict (``to_dict``) that is written into every run folder and
travels on the bus, so a worker started with only a router address learns what to run.
Defaults are the paper settings (thesis Table 1 and the published NSR-ES Frostbite config).
"""

from __future__ import annotations

import dataclasses
import enum
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, get_type_hints

from common.limits import (
    MAX_BC_STEPS,
    MAX_INT,
    MAX_K,
    MAX_NOISE_TABLE,
    MAX_REF_BATCH,
    MAX_TASKS,
    MAX_THETA,
    RUN_ID_PATTERN,
)

__all__ = [
    "PROVENANCE",
    "Algorithm",
    "BCKind",
    "Config",
    "ConfigError",
    "EnvConfig",
    "GradientScale",
    "NoveltyConfig",
    "NoveltyKind",
    "PolicyConfig",
    "PolicyKind",
    "RunConfig",
    "StrategyConfig",
    "config_difference",
    "flat_config",
    "load_config",
    "preset_path",
]


def _config_dir() -> Path:
    """configs/ of a source checkout, else the presets shipped as package nsres_configs."""
    source = Path(__file__).resolve().parent.parent / "configs"
    if source.is_dir():
        return source
    import importlib.resources

    return Path(str(importlib.resources.files("nsres_configs")))


CONFIG_DIR = _config_dir()


class ConfigError(ValueError):
    """A config value is missing, of the wrong type or out of range; the message names it."""


@dataclass(frozen=True)
class Bounds:
    """The range a numeric field must lie in, kept as the field's metadata."""

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    even: bool = False

    def holds(self, value: float) -> bool:
        """Whether value lies in the range (and is even, if it must be)."""
        return not (
            (self.ge is not None and value < self.ge)
            or (self.gt is not None and value <= self.gt)
            or (self.le is not None and value > self.le)
            or (self.lt is not None and value >= self.lt)
            or (self.even and value % 2 != 0)
        )

    def __str__(self) -> str:
        """The range as the error states it, e.g. ``an even integer in [2, 100000]``."""
        low = self.ge if self.ge is not None else self.gt
        high = self.le if self.le is not None else self.lt
        kind = "an even integer " if self.even else ""
        if low is not None and high is not None:
            left, right = "[" if self.gt is None else "(", "]" if self.lt is None else ")"
            return f"{kind}in {left}{_num(low)}, {_num(high)}{right}"
        if low is not None:
            return f"{kind}{'>=' if self.gt is None else '>'} {_num(low)}"
        return f"{kind}{'<=' if self.lt is None else '<'} {_num(high)}"


def _num(value: float | None) -> str:
    """A bound as written: 1 for 1.0, 0.5 for 0.5, integers in full."""
    if isinstance(value, float) and value.is_integer():
        return str(int(value))
    return str(value)


def bounded(default: Any, **bounds: Any) -> Any:
    """A dataclass field with its range: ``k: int = bounded(10, ge=1, le=MAX_K)``."""
    return field(default=default, metadata={"bounds": Bounds(**bounds)})


class Algorithm(enum.StrEnum):
    """Which score drives the ES update (eq. 3 and its baselines)."""

    ES = "es"
    NS_ES = "ns-es"
    NSR_ES = "nsr-es"
    NSRA_ES = "nsra-es"


class NoveltyKind(enum.StrEnum):
    """Novelty estimator: KNN (eq. 5), LID (eq. 6) or an adaptive mix of both."""

    KNN = "knn"
    LID = "lid"
    HYBRID = "hybrid"


class BCKind(enum.StrEnum):
    """Behaviour characterisation: RAM sequence (§4.1), final RAM, final observation, the
    env's own behaviour vector (``env-behaviour``: e.g. the maze's final (x, y), as in
    Lehman & Stanley 2011; float32, read from the env when the episode ends), or that vector
    along the episode (``env-trajectory``: read after ``novelty.trajectory_points`` evenly
    spaced steps and concatenated).
    """

    AUTO = "auto"
    RAM_SEQUENCE = "ram-sequence"
    RAM_FINAL = "ram-final"
    FINAL_OBS = "final-obs"
    ENV_BEHAVIOUR = "env-behaviour"
    ENV_TRAJECTORY = "env-trajectory"


class GradientScale(enum.StrEnum):
    """The factor in front of the ES gradient's sum Σ_i s_i·sign_i·ε_i.

    ``published``: 1/(number of episodes), as the code the thesis ran (Conti et al.'s
    ``nses.py``: ``g /= returns_n2.size``, no 1/σ). ``eq3``: 1/(nσ), as eq. 3 is written.
    Under Adam the factor matters only against the L2 term: with ``eq3`` and σ = 0.02, l2·θ
    weighs 50× less than in the setup the hyper-parameters come from.
    """

    PUBLISHED = "published"
    EQ3 = "eq3"


class PolicyKind(enum.StrEnum):
    """Policy network: the Atari CNN of §5.2.2, an MLP, or chosen from the env."""

    AUTO = "auto"
    ATARI_CNN = "atari-cnn"
    MLP = "mlp"


@dataclass(frozen=True)
class EnvConfig:
    """Which environment the episodes run in."""

    id: str = "Frostbite"
    """An ALE game name (``Frostbite``, ``SpaceInvaders``) or any gymnasium env id."""
    frame_skip: int = bounded(4, ge=1, le=MAX_INT)
    """Atari: emulator frames per agent step (the last two are max-pooled)."""
    noop_max: int = bounded(30, ge=0, le=MAX_INT)
    """Atari: 1 to this many random no-op frames at reset, drawn from the episode seed (0: none)."""
    sticky_actions: float = bounded(0.0, ge=0.0, le=1.0)
    """Atari: probability of repeating the previous action (0 = off, the thesis setting)."""
    fire_reset: bool = True
    """Atari: FIRE, then action 2, each for a frame skip, at reset where the game has FIRE."""
    timestep_limit: int = bounded(5000, ge=1, le=MAX_BC_STEPS)
    """Maximum agent steps per episode."""
    scale_observations: bool = True
    """Non-Atari: map each observation dimension with finite bounds onto [-1, 1]."""


@dataclass(frozen=True)
class PolicyConfig:
    """The policy network; θ is always one flat float32 vector."""

    kind: PolicyKind = PolicyKind.AUTO
    """``auto`` takes the CNN for Atari and the MLP otherwise."""
    hidden: tuple[int, ...] = (64, 64)
    """MLP hidden layer sizes."""
    ref_batch_size: int = bounded(128, ge=1, le=MAX_REF_BATCH)
    """Virtual batch normalisation: observations in the reference batch (§4.3.1)."""


@dataclass(frozen=True)
class NoveltyConfig:
    """How novelty is measured against the archive."""

    kind: NoveltyKind = NoveltyKind.LID
    """The estimator that drives the search; both KNN and LID are always logged."""
    k: int = bounded(10, ge=1, le=MAX_K)
    """Neighbourhood size for KNN and LID."""
    bc: BCKind = BCKind.AUTO
    """``auto``: RAM sequence for Atari, the env's behaviour vector if it has one, else the
    final observation."""
    hybrid_knn_weight: float = bounded(0.5, ge=0.0, le=1.0)
    """Hybrid: initial weight of rank(KNN); 1 − weight goes to rank(LID)."""
    hybrid_delta: float = bounded(0.05, ge=0.0, le=1.0)
    """Hybrid: step of the KNN weight (up on improvement, down on stall)."""
    lid_clip: bool = True
    """LID: clip each estimate to [0, d], d the BC's dimension. The thesis states eq. 6 with
    no clip; ``false`` keeps its value, except where it diverges (all k distances equal),
    where it still takes d."""
    trajectory_points: int = bounded(10, ge=1, le=MAX_BC_STEPS)
    """``env-trajectory``: how many times along the episode the env's behaviour is read."""
    bc_custom: str = ""
    """The name of a BC registered in this process (``nsres.register_bc``); when set it
    replaces ``bc``. Every process that plays the run's episodes must register it."""


@dataclass(frozen=True)
class StrategyConfig:
    """The evolution strategy (Algorithm 1)."""

    algorithm: Algorithm = Algorithm.NSR_ES
    """ES, NS-ES, NSR-ES or NSRA-ES."""
    population: int = bounded(1000, ge=2, le=MAX_TASKS, even=True)
    """Perturbed episodes per generation (mirrored pairs, so even)."""
    meta_population: int = bounded(3, ge=1, le=MAX_INT)
    """M, the number of parents θ_m (thesis Table 1)."""
    learning_rate: float = bounded(0.01, gt=0.0)
    """Adam step size η."""
    sigma: float = bounded(0.02, gt=0.0)
    """Noise standard deviation σ."""
    l2: float = bounded(0.005, ge=0.0)
    """L2 coefficient (weight decay) in the ascent direction."""
    gradient_scale: GradientScale = GradientScale.PUBLISHED
    """``published`` (the reference code: 1/episodes) or ``eq3`` (1/(nσ))."""
    adam_beta1: float = bounded(0.9, ge=0.0, lt=1.0)
    """Adam β1."""
    adam_beta2: float = bounded(0.999, ge=0.0, lt=1.0)
    """Adam β2."""
    adam_epsilon: float = bounded(1e-8, gt=0.0)
    """Adam ε."""
    nsra_weight: float = bounded(1.0, ge=0.0, le=1.0)
    """NSRA-ES: initial reward weight w (Conti et al. 2018 start at 1)."""
    nsra_delta: float = bounded(0.05, ge=0.0, le=1.0)
    """NSRA-ES: step of w."""
    patience: int = bounded(10, ge=1, le=MAX_INT)
    """NSRA-ES and hybrid: generations without a new best eval return before a stall step."""
    noise_table_size: int = bounded(2**25, ge=1024, le=MAX_NOISE_TABLE)
    """Floats in the shared noise table every ε is sliced from (33.5 M = 128 MiB)."""
    noise_seed: int = bounded(123, ge=0, le=MAX_INT)
    """Seed of the shared noise table."""


@dataclass(frozen=True)
class RunConfig:
    """Budget, seed and output of one run."""

    run_id: str = ""
    """Run id used in bus keys and the run folder; empty means derived from preset and time."""
    seed: int = bounded(0, ge=0, le=MAX_INT)
    """Seed of everything that is random in the run."""
    generations: int = bounded(100, ge=1, le=MAX_INT)
    """Generations of Algorithm 1."""
    eval_episodes: int = bounded(1, ge=1, le=MAX_TASKS)
    """Episodes of the unperturbed θ after each update; the first one's BC joins the archive."""
    out_dir: str = "runs"
    """Folder that holds ``<run_id>/``."""
    verify_fraction: float = bounded(0.0, ge=0.0, le=1.0)
    """Fraction of each job's tasks the master has a second, different worker play again and
    compares bit for bit (0: none, 1: every task, at twice the episodes)."""
    verify_trusted: float = bounded(0.0, ge=0.0, le=1.0)
    """Fraction of each job's tasks the master replays itself and compares with the worker's
    result: it catches each lie with this chance however many worker logins collude."""


@dataclass(frozen=True)
class Config:
    """A whole experiment."""

    env: EnvConfig = field(default_factory=EnvConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    novelty: NoveltyConfig = field(default_factory=NoveltyConfig)
    strategy: StrategyConfig = field(default_factory=StrategyConfig)
    run: RunConfig = field(default_factory=RunConfig)
    preset: str = ""
    """Name of the preset this config came from (informational)."""

    def to_dict(self) -> dict[str, Any]:
        """Plain, msgpack- and TOML-friendly dict of every field."""
        return _plain(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Config:
        """Build and validate a config from a nested dict (unknown keys are errors)."""
        return _build(cls, data, "")

    def replace(self, **overrides: Any) -> Config:
        """A copy with dotted overrides applied, e.g. ``replace(**{"env.id": "Alien"})``."""
        data = self.to_dict()
        for dotted, value in overrides.items():
            _set_dotted(data, dotted, value)
        return Config.from_dict(data)


def config_difference(
    a: Config,
    b: Config,
    ignore: tuple[str, ...] = ("preset",),
    names: tuple[str, str] = ("on disk", "requested"),
) -> str | None:
    """The first field (besides those in ignore) where two configs differ, as text, or None:
    ``key: <a's value> on disk, <b's value> requested`` (``names`` words the two sides)."""
    fa, fb = flat_config(a.to_dict()), flat_config(b.to_dict())
    for key in sorted(set(fa) | set(fb)):
        if key not in ignore and fa.get(key) != fb.get(key):
            return f"{key}: {fa.get(key)!r} {names[0]}, {fb.get(key)!r} {names[1]}"
    return None


def flat_config(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested config dict as {dotted.key: value} (top-level fields keep their name)."""
    out: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, dict):
            out |= flat_config(value, f"{prefix}{key}.")
        else:
            out[f"{prefix}{key}"] = value
    return out


def _plain(value: Any) -> Any:
    """Enums to their values and tuples to lists, recursively."""
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _set_dotted(data: dict[str, Any], dotted: str, value: Any) -> None:
    """Set data['a']['b'] for 'a.b', naming the key if a section does not exist. A table
    given for a section ({"strategy": {"sigma": 0.1}}) sets those of its fields only."""
    if not isinstance(dotted, str):
        raise ConfigError(
            f"a config override's key must be a 'section.field' string, got {dotted!r}"
        )
    *sections, leaf = dotted.split(".")
    node = data
    for section in sections:
        if not isinstance(node.get(section), dict):
            raise ConfigError(f"unknown config section {section!r} in {dotted!r}")
        node = node[section]
    if leaf not in node:
        raise ConfigError(f"unknown config field {dotted!r}")
    if isinstance(node[leaf], dict):
        if not isinstance(value, Mapping):
            example = f"{dotted}.{next(iter(node[leaf]))}"
            raise ConfigError(f"{dotted!r} is a section: set its fields, e.g. {example!r}")
        for key, item in value.items():
            _set_dotted(data, f"{dotted}.{key}" if isinstance(key, str) else key, item)
        return
    node[leaf] = value


def _build(cls: type, data: Any, prefix: str) -> Any:
    """Recursively build dataclass cls from data, converting and validating each field."""
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix or 'config'} must be a table, got {type(data).__name__}")
    hints = get_type_hints(cls)
    names = {f.name for f in fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ConfigError(f"unknown config field {prefix + sorted(unknown)[0]!r}")
    kwargs = {}
    for name in names & set(data):
        kwargs[name] = _convert(hints[name], data[name], f"{prefix}{name}")
    obj = cls(**kwargs)
    _validate(obj, prefix)
    return obj


def _convert(hint: Any, value: Any, name: str) -> Any:
    """Convert one TOML/CLI value to the field's type, or raise ConfigError naming the field."""
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return _build(hint, value, f"{name}.")
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        try:
            return hint(value)
        except ValueError:
            choices = ", ".join(m.value for m in hint)
            raise ConfigError(f"{name} must be one of {choices}; got {value!r}") from None
    if hint is bool:
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0"):
            return value.lower() in ("true", "1")
        if not isinstance(value, bool):
            raise ConfigError(f"{name} must be true or false, got {value!r}")
        return value
    if hint in (int, float, str):
        return _scalar(hint, value, name)
    if getattr(hint, "__origin__", None) is tuple:
        if isinstance(value, str):
            value = [v for v in re.split(r"[,\s]+", value.strip("[]() ")) if v]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{name} must be a list, got {value!r}")
        return tuple(_scalar(int, v, name) for v in value)
    raise ConfigError(f"{name}: unsupported field type {hint}")


def _scalar(kind: type, value: Any, name: str) -> Any:
    """int/float/str conversion that refuses lossy or surprising inputs."""
    if isinstance(value, bool) and kind is not str:
        raise ConfigError(f"{name} must be a number, got {value!r}")
    try:
        if kind is int:
            if isinstance(value, float) and not value.is_integer():
                raise ValueError
            return int(value)
        if kind is float:
            out = float(value)
            if out != out or out in (float("inf"), float("-inf")):
                raise ValueError
            return out
        if not isinstance(value, str):
            raise TypeError
        return value
    except (TypeError, ValueError):
        what = "a string" if kind is str else f"a finite {kind.__name__}"
        raise ConfigError(f"{name} must be {what}, got {value!r}") from None


def _validate(obj: Any, prefix: str) -> None:
    """Check the range rules of every field of obj; the error names the field."""
    for f in fields(obj):
        bounds = f.metadata.get("bounds")
        value = getattr(obj, f.name)
        if bounds is not None and not bounds.holds(value):
            raise ConfigError(f"{prefix}{f.name} must be {bounds}, got {value!r}")
    if prefix == "run." and obj.run_id and not re.fullmatch(RUN_ID_PATTERN, obj.run_id):
        raise ConfigError(f"run.run_id must match {RUN_ID_PATTERN}, got {obj.run_id!r}")
    if prefix == "policy." and any(not 1 <= h <= MAX_THETA for h in obj.hidden):
        raise ConfigError(f"policy.hidden sizes must be in [1, {MAX_THETA}], got {obj.hidden!r}")


def preset_path(name: str) -> Path:
    """Path of a preset: a file path, or a name in configs/ (with or without .toml)."""
    path = Path(name)
    if path.suffix == ".toml" and path.exists():
        return path
    candidate = CONFIG_DIR / (name if name.endswith(".toml") else f"{name}.toml")
    if not candidate.exists():
        if len(path.parts) > 1:  # a path, not a name in configs/
            raise ConfigError(f"no config file at {name}: check the path")
        known = ", ".join(sorted(p.stem for p in CONFIG_DIR.glob("*.toml")))
        raise ConfigError(f"unknown preset {name!r}; known presets: {known}")
    return candidate


def parse_overrides(items: list[str]) -> dict[str, str]:
    """``["section.field=value", ...]`` (the CLI's --set) as a dict of dotted overrides."""
    overrides: dict[str, str] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set takes SECTION.FIELD=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        overrides[key.strip()] = value.strip()
    return overrides


PROVENANCE = "provenance"
"""A run's config.toml also records the nsres version and git commit in this table; it is not
a config section, and loading the file skips it."""


def load_config(preset: str | None = None, overrides: dict[str, Any] | None = None) -> Config:
    """Load a TOML preset (or the defaults) and apply dotted overrides."""
    data: dict[str, Any] = Config().to_dict()
    if preset:
        path = preset_path(preset)
        try:
            loaded = tomllib.loads(path.read_text())
        except OSError as err:  # a folder named x.toml, a file it may not read
            raise ConfigError(f"preset {path}: cannot read it: {err.strerror or err}") from None
        except (UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
            raise ConfigError(f"preset {path}: not a TOML file ({err})") from None
        loaded.pop(PROVENANCE, None)
        try:
            for section, values in loaded.items():
                _set_dotted(data, section, values)
        except ConfigError as err:
            raise ConfigError(f"preset {path}: {err}") from None
        data["preset"] = loaded.get("preset") or path.stem  # a resolved config keeps its own
    for dotted, value in (overrides or {}).items():
        _set_dotted(data, dotted, value)
    return Config.from_dict(data)
