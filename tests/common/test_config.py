"""Config: presets load, overrides apply, bad values raise ConfigError naming the field."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Any

import msgpack
import pytest

from common.config import (
    CONFIG_DIR,
    Algorithm,
    BCKind,
    Config,
    ConfigError,
    NoveltyKind,
    PolicyKind,
    flat_config,
    load_config,
    preset_path,
)
from common.limits import MAX_INT

PRESETS = sorted(CONFIG_DIR.glob("*.toml"))


def test_there_are_presets() -> None:
    names = {p.stem for p in PRESETS}
    assert {"quickstart", "frostbite-knn", "frostbite-lid"} <= names


@pytest.mark.parametrize("path", PRESETS, ids=[p.stem for p in PRESETS])
def test_every_preset_loads_with_its_values(path: Path) -> None:
    config = load_config(path.stem)
    assert config.preset == path.stem
    resolved = config.to_dict()
    # Every value in the TOML file is what the resolved config holds.
    for section, values in tomllib.loads(path.read_text()).items():
        for key, value in values.items():
            assert resolved[section][key] == value, f"{section}.{key}"
    # A path to the file works as well as the name.
    assert load_config(str(path)) == config


def test_defaults_are_the_thesis_table_1_settings() -> None:
    s = Config().strategy
    assert (s.learning_rate, s.sigma, s.meta_population) == (0.01, 0.02, 3)
    assert s.algorithm is Algorithm.NSR_ES


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"strategy.population": 7}, "strategy.population"),
        ({"strategy.population": 0}, "strategy.population"),
        ({"strategy.sigma": -0.1}, "strategy.sigma"),
        ({"strategy.sigma": 0.0}, "strategy.sigma"),
        ({"strategy.learning_rate": -1}, "strategy.learning_rate"),
        ({"strategy.l2": -0.5}, "strategy.l2"),
        ({"strategy.adam_beta1": 1.0}, "strategy.adam_beta1"),
        ({"strategy.nsra_weight": 1.5}, "strategy.nsra_weight"),
        ({"strategy.noise_table_size": 100}, "strategy.noise_table_size"),
        ({"novelty.k": 0}, "novelty.k"),
        ({"novelty.hybrid_knn_weight": -0.1}, "novelty.hybrid_knn_weight"),
        ({"env.frame_skip": 0}, "env.frame_skip"),
        ({"env.sticky_actions": 2.0}, "env.sticky_actions"),
        ({"run.eval_episodes": 0}, "run.eval_episodes"),
        ({"run.run_id": "has space"}, "run.run_id"),
        ({"policy.hidden": [16, 0]}, "policy.hidden"),
        # unknown fields and sections
        ({"strategy.populaton": 10}, "strategy.populaton"),
        ({"nosuch.field": 1}, "nosuch"),
        # unknown enum values
        ({"strategy.algorithm": "nsrr-es"}, "strategy.algorithm"),
        ({"novelty.kind": "kmeans"}, "novelty.kind"),
        ({"novelty.bc": "pixels"}, "novelty.bc"),
        ({"policy.kind": "transformer"}, "policy.kind"),
        # wrong types
        ({"strategy.population": "many"}, "strategy.population"),
        ({"strategy.population": 10.5}, "strategy.population"),
        ({"strategy.population": True}, "strategy.population"),
        ({"strategy.sigma": "small"}, "strategy.sigma"),
        ({"strategy.sigma": float("nan")}, "strategy.sigma"),
        ({"env.fire_reset": 3}, "env.fire_reset"),
        ({"policy.hidden": 16}, "policy.hidden"),
        ({"policy.hidden": "a,b"}, "policy.hidden"),
        ({"env": 3}, "env"),
    ],
)
def test_bad_values_raise_config_error_naming_the_field(overrides: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        load_config(None, overrides)


def test_config_error_is_a_value_error() -> None:
    assert issubclass(ConfigError, ValueError)


def test_bound_in_the_message_is_the_real_bound() -> None:
    with pytest.raises(ConfigError, match="1024"):
        load_config(None, {"strategy.noise_table_size": 100})


def test_unknown_field_in_from_dict_is_named() -> None:
    with pytest.raises(ConfigError, match=r"'strategy\.bogus'"):
        Config.from_dict({"strategy": {"bogus": 1}})


def test_unknown_preset_raises_listing_the_known_ones() -> None:
    with pytest.raises(ConfigError, match=r"nosuchpreset.*quickstart"):
        load_config("nosuchpreset")
    with pytest.raises(ConfigError, match="nosuchpreset"):
        preset_path("nosuchpreset.toml")


def test_a_config_path_that_is_not_there_is_named_as_a_path(tmp_path: Path) -> None:
    """A mistyped run folder listed every preset, as if the path were a preset's name."""
    missing = tmp_path / "runs" / "r1" / "config.toml"
    for source in (missing, missing.with_suffix(""), "runs/r1/config.toml"):
        with pytest.raises(ConfigError, match=r"no config file at .*check the path$") as err:
            load_config(str(source))
        assert "known presets" not in str(err.value)


def test_broken_toml_raises_config_error(tmp_path: Path) -> None:
    bad = tmp_path / "broken.toml"
    bad.write_text("[env\nid = 'Frostbite'\n")
    with pytest.raises(ConfigError, match=r"broken\.toml"):
        load_config(str(bad))


def test_preset_with_an_unknown_field_raises(tmp_path: Path) -> None:
    bad = tmp_path / "typo.toml"
    bad.write_text("[strategy]\nsigmaa = 0.1\n")
    with pytest.raises(ConfigError, match=r"typo\.toml: unknown config field .strategy\.sigmaa"):
        load_config(str(bad))


def test_a_table_for_a_section_sets_only_its_fields() -> None:
    """{"strategy": {"population": 4}} changes the population and keeps the preset's
    sigma and algorithm (it once replaced the section with the code's defaults)."""
    preset = load_config("maze-es")
    for nested in ({"strategy": {"population": 4}}, {"strategy": {"population": "4"}}):
        config = load_config("maze-es", nested)
        assert config.strategy.population == 4
        assert config.strategy.sigma == preset.strategy.sigma != Config().strategy.sigma
        assert config.strategy.algorithm == preset.strategy.algorithm == Algorithm.ES
        assert config.strategy.noise_table_size == preset.strategy.noise_table_size
    again = preset.replace(strategy={"population": 4}, **{"run.generations": 3})
    assert (again.strategy.population, again.run.generations) == (4, 3)
    assert again.strategy.sigma == preset.strategy.sigma


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"strategy": 4}, "'strategy' is a section: set its fields, e.g. 'strategy."),
        ({"strategy": {"populaton": 3}}, "unknown config field 'strategy.populaton'"),
        ({5: 1}, "key must be a 'section.field' string, got 5"),
        ({"env.id": 5}, "env.id must be a string, got 5"),
        ({"novelty.bc_custom": None}, "novelty.bc_custom must be a string, got None"),
    ],
)
def test_an_override_of_the_wrong_form_is_named(overrides: dict, message: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_config("maze-es", overrides)
    assert message in str(err.value)


def test_overrides_apply_on_top_of_a_preset() -> None:
    base = load_config("quickstart")
    config = load_config("quickstart", {"strategy.population": 8, "novelty.kind": "knn"})
    assert config.strategy.population == 8
    assert config.novelty.kind is NoveltyKind.KNN
    # everything else is the preset's
    assert config.env == base.env
    assert config.strategy.noise_table_size == base.strategy.noise_table_size


@pytest.mark.parametrize(
    ("dotted", "text", "value"),
    [
        ("strategy.population", "16", 16),
        ("strategy.sigma", "0.05", 0.05),
        ("strategy.sigma", 1, 1.0),
        ("env.fire_reset", "false", False),
        ("env.fire_reset", "TRUE", True),
        ("env.fire_reset", "0", False),
        ("policy.hidden", "16,16", (16, 16)),
        ("policy.hidden", "[32, 8]", (32, 8)),
        ("policy.hidden", [4], (4,)),
        ("novelty.bc", "ram-final", BCKind.RAM_FINAL),
        ("policy.kind", "mlp", PolicyKind.MLP),
        ("strategy.algorithm", "nsra-es", Algorithm.NSRA_ES),
        ("run.generations", 3.0, 3),
    ],
)
def test_cli_style_overrides_are_converted(dotted: str, text: Any, value: Any) -> None:
    config = load_config(None, {dotted: text})
    section, name = dotted.split(".")
    got = getattr(getattr(config, section), name)
    assert got == value
    assert type(got) is type(value)


def test_replace_applies_dotted_overrides_and_validates() -> None:
    config = Config()
    changed = config.replace(**{"env.id": "Alien", "strategy.population": 10})
    assert changed.env.id == "Alien" and changed.strategy.population == 10
    assert config.env.id == "Frostbite"  # the original is untouched
    with pytest.raises(ConfigError, match=r"strategy\.population"):
        config.replace(**{"strategy.population": 9})


def is_plain(value: Any) -> bool:
    """Only what TOML and msgpack carry: dicts, lists and scalars (no enums, no tuples)."""
    if isinstance(value, dict):
        return all(isinstance(k, str) and is_plain(v) for k, v in value.items())
    if isinstance(value, list):
        return all(is_plain(v) for v in value)
    return type(value) in (str, int, float, bool)


@pytest.mark.parametrize("path", PRESETS[:2], ids=[p.stem for p in PRESETS[:2]])
def test_to_dict_from_dict_round_trip(path: Path) -> None:
    config = load_config(path.stem, {"policy.hidden": [3, 5], "novelty.bc": "ram-final"})
    data = config.to_dict()
    assert is_plain(data)
    assert Config.from_dict(data) == config
    assert Config.from_dict(data).to_dict() == data


def test_default_round_trip() -> None:
    assert Config.from_dict(Config().to_dict()) == Config()


INT_FIELDS = sorted(
    key
    for key, value in flat_config(Config().to_dict()).items()
    if isinstance(value, int) and not isinstance(value, bool)
)


@pytest.mark.parametrize("key", INT_FIELDS)
def test_no_int_field_takes_more_than_the_wire_carries(key: str) -> None:
    """Beyond int64 the config travels in no message: ``nsres run --generations 10**20``
    started every service, and its master died on msgpack's `OverflowError: Integer value
    out of range`. Now the field is named when the config is loaded."""
    with pytest.raises(ConfigError, match=rf"^{re.escape(key)} must be "):
        load_config(None, {key: MAX_INT + 1})


def test_a_config_at_the_int64_bounds_packs_as_the_wire_packs_it() -> None:
    config = load_config(None, {"run.generations": MAX_INT, "strategy.patience": MAX_INT})
    assert msgpack.unpackb(msgpack.packb(config.to_dict())) == config.to_dict()
    with pytest.raises(ConfigError, match=r"^policy\.hidden sizes must be in \[1, 50000000\]"):
        load_config(None, {"policy.hidden": [64, MAX_INT + 1]})
