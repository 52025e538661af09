"""Scenario loading: the paper's numbers arrive intact; bad files are refused with the key named."""

import dataclasses
import re
import tomllib

import numpy as np
import pytest

from rpod.scenario.config import DEFAULT_CONFIG, ConfigError, load_scenario, scenario_from_table


def table():
    return tomllib.loads(DEFAULT_CONFIG.read_text())


def test_paper_values(sc):
    assert sc.mass == pytest.approx(30322.9)
    np.testing.assert_array_equal(sc.force_limit, [790.80] * 3)
    np.testing.assert_array_equal(sc.torque_limit, [2534.91] * 3)
    np.testing.assert_array_equal(sc.port_body, [4.479, 0, 0])
    np.testing.assert_array_equal(sc.port_target, [-3.25, 0, 0])
    assert sc.dock_vx == (0.05, 0.15)
    assert (sc.gamma1, sc.gamma2, sc.c, sc.d) == (0.98, 0.995, 10.0, 1000.0)
    assert sc.ranges["train"].omega_deg_s == 10.0 and sc.ranges["test"].r_m == 2.0
    # r_col: LM port to the farthest box corner, box x in [-3.25, 3.25], 7 m x 7 m
    assert sc.r_col == pytest.approx(np.sqrt(6.5 ** 2 + 3.5 ** 2 + 3.5 ** 2))


def test_scenario_is_immutable(sc):
    with pytest.raises(dataclasses.FrozenInstanceError):
        sc.mass = 1.0
    with pytest.raises(ValueError):
        sc.inertia[0, 0] = 1.0


def test_hash_ignores_training_section_but_not_physics():
    t = table()
    base = scenario_from_table(t).hash
    t["train"]["num_envs"] = 7
    assert scenario_from_table(t).hash == base
    t["chaser"]["mass_kg"] = 30000.0
    assert scenario_from_table(t).hash != base


@pytest.mark.parametrize("mutate, key", [
    (lambda t: t["chaser"].pop("mass_kg"), "chaser.mass_kg"),
    (lambda t: t["chaser"].__setitem__("mass_kg", -5.0), "chaser.mass_kg"),
    (lambda t: t["chaser"].__setitem__("mass_kg", "heavy"), "chaser.mass_kg"),
    (lambda t: t["chaser"]["inertia_kgm2"][0].__setitem__(1, 1.0), "chaser.inertia_kgm2"),
    (lambda t: t["chaser"].__setitem__("inertia_kgm2", [[1, 0, 0], [0, -1, 0], [0, 0, 1]]), "chaser.inertia_kgm2"),
    (lambda t: t["chaser"].__setitem__("force_limit_N", [1.0, 2.0]), "chaser.force_limit_N"),
    (lambda t: t["dock"].__setitem__("port_vx_m_s", [0.2, 0.1]), "dock.port_vx_m_s"),
    (lambda t: t["reward"].__setitem__("gamma1", 1.5), "reward.gamma1"),
    (lambda t: t.pop("lqr"), "lqr"),
    (lambda t: t["time"].__setitem__("substeps", 0), "time.substeps"),
])
def test_bad_config_names_the_key(mutate, key):
    t = table()
    mutate(t)
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        scenario_from_table(t)


def test_unreadable_and_invalid_files(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_scenario(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = [unclosed")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_scenario(bad)


def test_edited_copy_changes_the_plant(tmp_path):
    """A copied config with another mass flies another plant (one source of truth)."""
    from rpod.dynamics.plant import step

    text = DEFAULT_CONFIG.read_text().replace("mass_kg = 30322.9", "mass_kg = 15000.0")
    p = tmp_path / "light.toml"
    p.write_text(text)
    light = load_scenario(p)
    x = np.zeros(13)
    x[6:10] = [1, 0, 0, 0]
    u = np.array([300.0, 0, 0, 0, 0, 0])
    dv = step(x, u, 1.0, light)[3]
    assert dv == pytest.approx(300.0 / 15000.0, rel=1e-12)


def test_dispersions_are_read_from_the_scenario_and_not_hashed():
    """[dispersions]: the fault campaign's ranges and navigation errors, as the file states them (read here
    with tomllib); changing them leaves the scenario hash (which policy files embed) as it is."""
    t = table()
    d = scenario_from_table(t).dispersions
    raw = t["dispersions"]
    assert d.mass_scale == tuple(raw["mass_scale"]) and d.inertia_scale == tuple(raw["inertia_scale"])
    assert (d.thrust_misalignment_deg, d.nav_position_m, d.nav_velocity_m_s, d.nav_attitude_deg, d.nav_rate_deg_s) \
        == tuple(raw[k] for k in ("thrust_misalignment_deg", "nav_position_m", "nav_velocity_m_s",
                                  "nav_attitude_deg", "nav_rate_deg_s"))
    base = scenario_from_table(t).hash
    raw["nav_position_m"] = 0.5
    assert scenario_from_table(t).hash == base
    del t["dispersions"]
    assert scenario_from_table(t).dispersions is None and scenario_from_table(t).hash == base


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.__setitem__("mass_scale", [1.02, 1.05]), "'dispersions.mass_scale' must be [low, high] with low <= 1"),
    (lambda d: d.__setitem__("inertia_scale", [0.9]), "dispersions.inertia_scale"),
    (lambda d: d.__setitem__("nav_rate_deg_s", -1.0), "dispersions.nav_rate_deg_s"),
    (lambda d: d.pop("nav_attitude_deg"), "missing key 'dispersions.nav_attitude_deg'"),
    (lambda d: d.__setitem__("nav_positon_m", 0.01), "unknown key 'dispersions.nav_positon_m'"),
])
def test_bad_dispersions_name_the_dotted_key(mutate, message):
    t = table()
    mutate(t["dispersions"])
    with pytest.raises(ConfigError, match=re.escape(message)):
        scenario_from_table(t)



def test_scenario_hash_is_the_one_policy_files_embed():
    """The hash covers the plant's tables only, as the raw TOML reads them: the shipped policy files embed
    8dcd097328862e9d, which both shipped configs must still give (they differ only in unhashed tables)."""
    from rpod.common.paths import REPO_ROOT

    assert load_scenario(DEFAULT_CONFIG).hash == "8dcd097328862e9d"
    assert load_scenario(REPO_ROOT / "configs" / "apollo-v1.toml").hash == "8dcd097328862e9d"


def _record_keys():
    """(dotted table, record class) of every table the reader checks at load time, walked from the records."""
    import dataclasses
    import typing

    from rpod.scenario.tables import ScenarioFile

    out = []

    def walk(cls, dotted):
        out.append((dotted, cls))
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            args = [a for a in typing.get_args(hints[f.name]) if a is not type(None)] or [hints[f.name]]
            if dataclasses.is_dataclass(args[0]):
                walk(args[0], f"{dotted}.{f.name}" if dotted else f.name)

    walk(ScenarioFile, "")
    return out


def _sub(t, dotted):
    for part in filter(None, dotted.split(".")):
        t = t[part]
    return t


@pytest.mark.parametrize("dotted, cls", _record_keys(), ids=lambda v: v if isinstance(v, str) else "")
def test_every_table_refuses_an_unknown_key_naming_the_known_ones_and_the_file(tmp_path, dotted, cls):
    from rpod.scenario.reader import table_keys

    t = table()
    _sub(t, dotted)["not_a_key"] = 1.0
    path = tmp_path / "typo.toml"
    path.write_text(_to_toml(t))
    with pytest.raises(ConfigError) as err:
        load_scenario(path)
    where = f"{dotted}.not_a_key" if dotted else "not_a_key"
    assert str(err.value) == f"{path}: unknown key '{where}' (known: {', '.join(table_keys(cls))})"


@pytest.mark.parametrize("dotted, cls", _record_keys(), ids=lambda v: v if isinstance(v, str) else "")
def test_every_required_key_is_required_and_named_with_the_file(tmp_path, dotted, cls):
    """Each key without a default, removed from the shipped file, is refused by its dotted name; a key with
    a default (an optional table or key) is not."""
    import dataclasses

    t0 = table()
    for f in dataclasses.fields(cls):
        if f.name not in _sub(t0, dotted):
            continue
        t = table()
        del _sub(t, dotted)[f.name]
        name = f"{dotted}.{f.name}" if dotted else f.name
        optional = f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        if optional:  # loads, unless a check across keys (a pair given together) names the table's key
            try:
                scenario_from_table(t, "x.toml")
            except ConfigError as exc:
                assert str(exc).startswith(f"x.toml: '{dotted}.") and "or neither" in str(exc)
            continue
        with pytest.raises(ConfigError, match=rf"^x\.toml: missing (key '|table \[){re.escape(name)}['\]]"):
            scenario_from_table(t, "x.toml")


def _to_toml(t):
    """A minimal TOML writer for the scenario table (numbers, strings, lists, nested tables)."""
    lines = []

    def val(v):
        if isinstance(v, str):
            return f'"{v}"'
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)

    def emit(d, name):
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
        if name:
            lines.append(f"[{name}]")
        lines.extend(f"{k} = {val(v)}" for k, v in scalars.items())
        for k, v in d.items():
            if isinstance(v, dict):
                emit(v, f"{name}.{k}" if name else k)

    emit(t, "")
    return "\n".join(lines) + "\n"


def test_toml_writer_round_trips_the_shipped_file():
    assert tomllib.loads(_to_toml(table())) == table()


def test_misspelt_key_is_refused_as_unknown_with_a_hint():
    t = table()
    t["chaser"]["mas_kg"] = t["chaser"].pop("mass_kg")
    message = ("f.toml: unknown key 'chaser.mas_kg' (known: mass_kg, inertia_kgm2, force_limit_N, torque_limit_Nm, "
               "port_body_m): a typo of 'chaser.mass_kg'?")
    with pytest.raises(ConfigError, match=re.escape(message)):
        scenario_from_table(t, "f.toml")


@pytest.mark.parametrize("key, value, message", [
    ("time.substeps", True, "'time.substeps' must be a positive integer, got True"),
    ("time.dt_s", float("nan"), "'time.dt_s' must be a finite number, got nan"),
    ("name", "", "'name' must be a non-empty string"),
    ("chaser.inertia_kgm2", [[1, 0], [0, 1]], "'chaser.inertia_kgm2' must be a 3x3 list of numbers"),
    ("reward.Q", [20.0] * 5 + [-1.0], "'reward.Q' must be > 0 in every component"),
    ("lqr.q_vel", [1.0, "x", 1.0], "'lqr.q_vel' must hold finite numbers"),
    ("reward.gamma2", 1.0, "'reward.gamma2' must be in (0, 1), got 1.0"),
    ("target.collision_box_x_m", [1.0, 1.0], "'target.collision_box_x_m' must be [low, high] with low < high"),
    ("chaser.port_body_m", [0, 0, 0], "'chaser.port_body_m' must not be the centre of mass"),
    ("baseline.att_damping", 0.0, "'baseline.att_damping' must be > 0, got 0.0"),
    ("ranges.test", 3.0, "'ranges.test' must be a table [ranges.test]"),
    ("train", 3.0, "'train' must be a table"),
])
def test_wrong_values_are_refused_with_file_key_and_value(key, value, message):
    t = table()
    *parents, last = key.split(".")
    _sub(t, ".".join(parents))[last] = value
    with pytest.raises(ConfigError, match="^" + re.escape("s.toml: " + message)):
        scenario_from_table(t, "s.toml")


def test_train_table_uses_the_same_reader():
    from rpod.train.hyperparams import train_config_from_table

    cfg = train_config_from_table(table()["train"], "a.toml")
    assert cfg.policy_hidden == (130, 88, 60) and cfg.total_steps == 32_768 and cfg.imitation_iterations == 10
    with pytest.raises(ConfigError, match=r"^a\.toml: unknown key 'train\.lr' \(known: total_steps, num_envs, "):
        train_config_from_table({"lr": 1.0}, "a.toml")
    with pytest.raises(ConfigError, match=re.escape("a.toml: 'train.minibatches' must divide train.num_envs * "
                                                    "train.rollout_steps (10 * 3)")):
        train_config_from_table({"num_envs": 10, "rollout_steps": 3}, "a.toml")
    with pytest.raises(ConfigError, match=re.escape("'train.edge_test_background' must be true or false")):
        train_config_from_table({"edge_test_background": 1})


def test_rta_table_record_reads_the_shipped_rta_table():
    """RtaTable, the typed record of [rta]: every value as the file states it (read with tomllib), the loop
    counts bounded, the recovery ranges ordered, an unknown key naming the known ones."""
    from rpod.scenario.reader import read_table, table_keys
    from rpod.scenario.tables import RtaTable

    raw = table()["rta"]
    r = read_table(RtaTable, raw, "rta", "c.toml")
    assert set(table_keys(RtaTable)) == set(raw)
    as_file = {k: list(v) if isinstance(v, tuple) else v for k, v in ((k, getattr(r, k)) for k in raw)}
    assert as_file == raw and isinstance(r.filter_sweeps, int)

    class Custom(ConfigError):
        pass

    for key, value, message in (("filter_sweeps", 0, "'rta.filter_sweeps' must be an integer in [1, 1000], got 0"),
                                ("hysteresis_steps", 2.0,
                                 "'rta.hysteresis_steps' must be an integer in [1, 1000], got 2.0"),
                                ("speed_decay", 1.5, "'rta.speed_decay' must be in (0, 1], got 1.5"),
                                ("recover_fov_deg", 95.0, "'rta.recover_fov_deg' must be in (0, 90)"),
                                ("recover_fov_range_m", 25.0, "'rta.recover_fov_range_m' must be < recover_range_m"),
                                ("typo_key", 1.0, "unknown key 'rta.typo_key' (known: hysteresis_steps, ")):
        with pytest.raises(Custom, match=re.escape("c.toml: " + message)):
            read_table(RtaTable, {**raw, key: value}, "rta", "c.toml", error=Custom)
