"""The scenario configuration: defaults, files, overrides and clear refusals."""

import pytest

from dorl_runtime.config import ConfigError, ScenarioConfig, apply_overrides, describe_fields, load_config


def test_defaults_are_the_basic_scenario():
    c = ScenarioConfig()
    assert (c.grid.rows, c.grid.cols, c.grid.cells, c.stations, c.drones, c.periods, c.timeslots) == (8, 8, 64, 4, 16, 8, 30)
    assert c.plans.per_group == 64 and c.plans.visited_cells == 2 and c.plans.reserve == 0.25


def test_every_field_is_documented():
    rows = describe_fields()
    assert len(rows) > 20
    assert all(desc for _, _, desc in rows), [n for n, _, d in rows if not d]


def test_toml_and_yaml_files(tmp_path):
    t = tmp_path / "s.toml"
    t.write_text("drones = 32\n[grid]\nrows = 10\ncols = 10\n")
    assert load_config(t).grid.cells == 100
    y = tmp_path / "s.yaml"
    y.write_text("stations: 9\nplans:\n  per_group: 16\n")
    c = load_config(y)
    assert c.stations == 9 and c.plans.per_group == 16


def test_overrides_apply_and_revalidate():
    c = apply_overrides(ScenarioConfig(), ["drones=64", "grid.rows=10", "energy.efficiency=0.8"])
    assert (c.drones, c.grid.rows, c.energy.efficiency) == (64, 10, 0.8)


@pytest.mark.parametrize(
    "override, words",
    [
        ("drones=0", ["drones", "0", "greater than or equal to 1"]),
        ("stations=5", ["stations=5", "perfect square"]),
        ("energy.efficiency=1.5", ["energy.efficiency", "1.5", "less than or equal to 1"]),
        ("grid.colz=3", ["grid.colz", "unknown field"]),
        ("plans.reserve=abc", ["plans.reserve", "abc"]),
        ("nonsense", ["field.path=value"]),
    ],
)
def test_bad_values_name_field_value_and_rule(override, words):
    with pytest.raises(ConfigError) as err:
        apply_overrides(ScenarioConfig(), [override])
    for w in words:
        assert w in str(err.value)


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("drones = [\n")
    with pytest.raises(ConfigError, match="bad.toml: not valid TOML"):
        load_config(bad)
    wrong = tmp_path / "wrong.toml"
    wrong.write_text("drones = -3\n")
    with pytest.raises(ConfigError, match=r"(?s)wrong.toml.*drones = -3"):
        load_config(wrong)
    other = tmp_path / "x.json"
    other.write_text("{}")
    with pytest.raises(ConfigError, match="unknown configuration format"):
        load_config(other)
