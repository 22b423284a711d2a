"""Config models: defaults, YAML round trip, typo hints, range checks, overrides, files, noise."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from explore_slam.config import (
    EXACT_ODOMETRY_SIGMA,
    ExplorerConfig,
    GridConfig,
    MotionConfig,
    RunConfig,
    SensorConfig,
    SlamConfig,
    apply_overrides,
    build_config,
    load_config_file,
    parse_config,
)
from explore_slam.errors import ConfigError, ExploreSlamError

ALPHAS = ("alpha1", "alpha2", "alpha3", "alpha4")


def config_error(data: object) -> str:
    """The message of the ConfigError that ``parse_config(data)`` must raise (one line)."""
    with pytest.raises(ConfigError) as info:
        parse_config(data)  # type: ignore[arg-type]
    msg = str(info.value)
    assert "\n" not in msg
    return msg


# ------------------------------------------------------------------------------ defaults


def test_defaults_validate_and_match_an_empty_config() -> None:
    cfg = RunConfig()
    assert parse_config({}) == cfg
    assert parse_config(None) == cfg
    # Revalidating the dumped defaults raises nothing: every default is inside its own range.
    assert RunConfig.model_validate(cfg.model_dump()) == cfg
    assert cfg.start == 1 and cfg.start_pose is None
    assert cfg.planner == "dfs" and cfg.noise == "default" and cfg.seed == 0
    assert cfg.grid.resolution_m is None


def test_budgets_left_unset_scale_with_the_space_to_explore() -> None:
    e = ExplorerConfig()
    assert e.max_steps is None and e.max_travel_m is None
    assert e.budgets(0.0) == (2000, 5000.0)  # the floors
    assert e.budgets(300.0) == (2000, 5000.0)  # a floor plan: the floors still
    assert e.budgets(5799.1) == (11599, pytest.approx(28995.5))  # 2 steps, 5 m per m^2
    assert e.budgets(-1.0) == (2000, 5000.0)
    # What is set stays, whatever the area; the other one scales.
    assert ExplorerConfig(max_steps=7).budgets(1e4) == (7, 50000.0)
    assert ExplorerConfig(max_travel_m=12.5).budgets(1e4) == (20000, 12.5)
    filled = e.with_budgets(1e4)
    assert (filled.max_steps, filled.max_travel_m) == (20000, 50000.0)
    assert e.max_steps is None  # a copy
    with pytest.raises(ConfigError, match="max_steps"):
        parse_config({"explorer": {"max_steps": 0}})


def test_register_legs_takes_its_modes_and_the_old_booleans() -> None:
    assert RunConfig().slam.register_legs == "away"
    for given, read in (("all", "all"), ("none", "none"), (True, "all"), (False, "none")):
        assert parse_config({"slam": {"register_legs": given}}).slam.register_legs == read
    assert "register_legs" in config_error({"slam": {"register_legs": "sometimes"}})


def test_config_error_is_a_package_error() -> None:
    assert issubclass(ConfigError, ExploreSlamError)


# ------------------------------------------------------------------------------ YAML round trip


def test_to_yaml_round_trips_defaults() -> None:
    cfg = RunConfig()
    text = cfg.to_yaml()
    assert parse_config(yaml.safe_load(text)) == cfg


def test_to_yaml_round_trips_non_defaults() -> None:
    cfg = parse_config(
        {
            "world": "some/dir/office.yaml",
            "start": None,
            "start_pose": [1.5, -2.25, 0.75],
            "planner": "sf",
            "seed": 12345,
            "noise": "off",
            "sensor": {"n_beams": 720, "max_range_m": 3.5, "range_sigma_m": 0.0},
            "grid": {"resolution_m": 0.05, "l_occ": 1.25},
            "slam": {"enabled": False, "optimizer": "batch"},
            "explorer": {"max_steps": 7},
        }
    )
    back = parse_config(yaml.safe_load(cfg.to_yaml()))
    assert back == cfg
    assert back.start_pose == (1.5, -2.25, 0.75)
    assert back.grid.resolution_m == 0.05
    assert back.slam.optimizer == "batch"
    # The text is plain YAML: the sections are nested mappings with the field names.
    data = yaml.safe_load(cfg.to_yaml())
    assert data["sensor"]["n_beams"] == 720
    assert data["start"] is None


# ------------------------------------------------------------------------------ unknown keys


def test_unknown_top_level_key_names_the_close_match() -> None:
    msg = config_error({"planer": "sf"})
    assert "'planer'" in msg
    assert "did you mean 'planner'" in msg


def test_unknown_section_key_names_the_close_match_with_its_section() -> None:
    msg = config_error({"sensor": {"max_rnage_m": 3.0}})
    assert "'sensor.max_rnage_m'" in msg
    assert "did you mean 'sensor.max_range_m'" in msg


def test_unknown_key_without_close_match_has_no_hint() -> None:
    msg = config_error({"grid": {"zzzzqqq": 1}})
    assert "'grid.zzzzqqq'" in msg
    assert "did you mean" not in msg


def test_every_section_rejects_unknown_keys() -> None:
    sections = ("sensor", "motion", "grid", "frontier", "navigation", "slam", "explorer", "sf")
    for section in (*sections, "cost"):
        msg = config_error({section: {"no_such_field": 1}})
        assert f"'{section}.no_such_field'" in msg


# ------------------------------------------------------------------------------ value ranges


@pytest.mark.parametrize(
    ("data", "key"),
    [
        ({"seed": -1}, "seed"),
        ({"seed": "abc"}, "seed"),
        ({"sensor": {"max_range_m": 0.0}}, "sensor.max_range_m"),
        ({"sensor": {"max_range_m": -2.0}}, "sensor.max_range_m"),
        ({"sensor": {"n_beams": 4}}, "sensor.n_beams"),
        ({"planner": "zigzag"}, "planner"),
        ({"noise": "loud"}, "noise"),
        ({"start": 0}, "start"),
        ({"start_pose": [1.0, 2.0]}, "start_pose"),
        ({"motion": {"alpha1": -0.1}}, "motion.alpha1"),
        ({"grid": {"l_free": 0.4}}, "grid.l_free"),
        ({"grid": {"resolution_m": 0.0}}, "grid.resolution_m"),
        ({"slam": {"optimizer": "gauss"}}, "slam.optimizer"),
        ({"sensor": 5}, "sensor"),
    ],
)
def test_out_of_range_values_name_their_key(data: dict[str, object], key: str) -> None:
    msg = config_error(data)
    # Tuple items are reported with their index ('start_pose.2'), so match the key's prefix.
    assert f"config '{key}" in msg


def test_out_of_range_message_shows_the_value() -> None:
    assert "-7" in config_error({"seed": -7})
    assert "zigzag" in config_error({"planner": "zigzag"})


def test_non_mapping_config_is_rejected() -> None:
    assert "mapping" in config_error([1, 2, 3])
    assert "mapping" in config_error("planner: sf")


def test_sections_validate_on_assignment() -> None:
    cfg = RunConfig()
    with pytest.raises(ValueError):
        cfg.sensor.max_range_m = -1.0
    assert cfg.sensor.max_range_m == SensorConfig().max_range_m


# ------------------------------------------------------------------------------ start rule


def test_start_or_start_pose_is_required() -> None:
    msg = config_error({"start": None})
    assert "start" in msg and "start_pose" in msg
    config_error({"start": None, "start_pose": None})


def test_start_pose_alone_is_enough_and_overrides_nothing_else() -> None:
    cfg = parse_config({"start": None, "start_pose": [1, 2, 3]})
    assert cfg.start is None
    assert cfg.start_pose == (1.0, 2.0, 3.0)
    # With the default start index left in place both are present; start_pose is documented
    # to override start, and validation accepts both.
    both = parse_config({"start_pose": [0.5, 0.5, 0.0]})
    assert both.start == 1 and both.start_pose == (0.5, 0.5, 0.0)
    assert parse_config({"start": 3}).start == 3


# ------------------------------------------------------------------------------ overrides


def test_apply_overrides_dotted_keys_and_yaml_types() -> None:
    data = {"sensor": {"n_beams": 90}, "planner": "dfs"}
    out = apply_overrides(
        data,
        [
            "seed=3",
            "sensor.max_range_m=2.5",
            "slam.enabled=false",
            "grid.resolution_m=null",
            "start_pose=[1.0, 2, -0.5]",
            "planner=sf",
            "world=maps/a=b.yaml",
            " explorer.max_steps = 12 ",
        ],
    )
    assert out["seed"] == 3 and isinstance(out["seed"], int)
    assert out["sensor"] == {"n_beams": 90, "max_range_m": 2.5}
    assert out["slam"] == {"enabled": False}
    assert out["grid"] == {"resolution_m": None}
    assert out["start_pose"] == [1.0, 2, -0.5]
    assert out["planner"] == "sf"
    assert out["world"] == "maps/a=b.yaml"  # split at the first '=' only
    assert out["explorer"] == {"max_steps": 12}
    # The input is left untouched, nested sections included.
    assert data == {"sensor": {"n_beams": 90}, "planner": "dfs"}
    cfg = parse_config(out)
    assert cfg.sensor.n_beams == 90 and cfg.sensor.max_range_m == 2.5
    assert cfg.slam.enabled is False and cfg.start_pose == (1.0, 2.0, -0.5)


def test_apply_overrides_later_wins_and_empty_value_is_null() -> None:
    out = apply_overrides({}, ["seed=1", "seed=2", "grid.resolution_m="])
    assert out == {"seed": 2, "grid": {"resolution_m": None}}


def test_apply_overrides_keeps_unparsable_yaml_as_text() -> None:
    out = apply_overrides({}, ["world=a: b: c"])
    assert out["world"] == "a: b: c"


def test_apply_overrides_result_is_validated_by_parse_config() -> None:
    out = apply_overrides({}, ["sensor.max_rnage_m=3"])
    assert "did you mean 'sensor.max_range_m'" in config_error(out)
    out = apply_overrides({}, ["seed=-4"])
    assert "'seed'" in config_error(out)


@pytest.mark.parametrize("item", ["seed", "sensor.max_range_m 3", "", "=5", "...=1"])
def test_set_without_key_value_is_rejected(item: str) -> None:
    with pytest.raises(ConfigError) as info:
        apply_overrides({}, [item])
    assert "key=value" in str(info.value)


# ------------------------------------------------------------------------------ config files


def test_load_config_file_reads_a_mapping(tmp_path: Path) -> None:
    p = tmp_path / "c.yaml"
    p.write_text("planner: sf\nsensor:\n  n_beams: 180\n")
    assert load_config_file(p) == {"planner": "sf", "sensor": {"n_beams": 180}}
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    assert load_config_file(empty) == {}


def test_load_config_file_missing(tmp_path: Path) -> None:
    p = tmp_path / "nope.yaml"
    with pytest.raises(ConfigError) as info:
        load_config_file(p)
    assert "not found" in str(info.value) and str(p) in str(info.value)


@pytest.mark.parametrize(
    "text",
    [
        "sensor: {n_beams: 90\nplanner: sf\n",  # truncated flow mapping
        "sensor:\n  n_beams: [1, 2\n",  # truncated list
        "planner: sf\n  seed: 3\n bad: : :\n",  # bad indentation
        "planner: 'sf\n",  # unterminated quote
    ],
)
def test_load_config_file_malformed_yaml(tmp_path: Path, text: str) -> None:
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config_file(p)
    msg = str(info.value)
    assert "malformed YAML" in msg and str(p) in msg and "\n" not in msg


def test_load_config_file_truncated_copy_of_a_real_dump(tmp_path: Path) -> None:
    text = RunConfig().to_yaml()
    cut = text[: text.index("start_pose")] + "start_pose: [1.0, 2.0\n"
    p = tmp_path / "cut.yaml"
    p.write_text(cut)
    with pytest.raises(ConfigError, match="malformed YAML"):
        load_config_file(p)


def test_load_config_file_list_and_scalar(tmp_path: Path) -> None:
    p = tmp_path / "list.yaml"
    p.write_text("- planner\n- sf\n")
    with pytest.raises(ConfigError, match="must hold a mapping, not list"):
        load_config_file(p)
    p.write_text("42\n")
    with pytest.raises(ConfigError, match="must hold a mapping, not int"):
        load_config_file(p)


def test_load_config_file_unreadable(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_config_file(tmp_path)  # a directory
    p = tmp_path / "bin.yaml"
    p.write_bytes(b"\xff\xfe\x00\x81planner")
    with pytest.raises(ConfigError):
        load_config_file(p)


def test_build_config_precedence(tmp_path: Path) -> None:
    p = tmp_path / "c.yaml"
    p.write_text("seed: 1\nplanner: sf\nsensor:\n  n_beams: 90\n")
    cfg = build_config(p, ["seed=2", "sensor.max_range_m=3"], seed=5, planner=None)
    assert cfg.seed == 5  # explicit field beats --set beats file
    assert cfg.planner == "sf"  # a None field leaves the file's value
    assert cfg.sensor.n_beams == 90 and cfg.sensor.max_range_m == 3.0
    assert build_config(None, ["seed=2"]).seed == 2


# ------------------------------------------------------------------------------ effective()


def test_effective_noise_off_zeroes_noise_and_leaves_original() -> None:
    cfg = parse_config(
        {
            "noise": "off",
            "sensor": {"range_sigma_m": 0.05, "n_beams": 90},
            "motion": {"alpha1": 0.1, "alpha2": 0.2, "alpha3": 0.3, "alpha4": 0.4},
        }
    )
    before = cfg.model_copy(deep=True)
    eff = cfg.effective()
    assert eff is not cfg
    assert eff.sensor.range_sigma_m == 0.0
    for name in ALPHAS:
        assert getattr(eff.motion, name) == 0.0
        assert getattr(cfg.motion, name) > 0.0
    assert cfg == before  # the original is untouched
    assert cfg.sensor.range_sigma_m == 0.05
    # The pose graph is told that odometry is exact: only its odometry sigmas change.
    assert eff.slam.odom_sigma_xy_per_m == EXACT_ODOMETRY_SIGMA
    assert eff.slam.odom_sigma_theta_per_m == EXACT_ODOMETRY_SIGMA
    assert cfg.slam == SlamConfig()
    changed = {k for k, v in eff.slam.model_dump().items() if v != getattr(cfg.slam, k)}
    assert all(k.startswith("odom_sigma") for k in changed), changed
    assert all(getattr(eff.slam, k) == EXACT_ODOMETRY_SIGMA for k in changed)
    # Everything else is unchanged.
    noise = {"sensor": {"range_sigma_m"}, "motion": set(ALPHAS), "slam": changed}
    assert eff.model_dump(exclude=noise) == cfg.model_dump(exclude=noise)
    assert eff.sensor.n_beams == 90
    # Replayable: the effective config survives its own YAML.
    assert parse_config(yaml.safe_load(eff.to_yaml())) == eff


def test_effective_noise_default_keeps_noise() -> None:
    cfg = RunConfig()
    eff = cfg.effective()
    assert eff == cfg
    assert eff.sensor.range_sigma_m == SensorConfig().range_sigma_m > 0.0
    assert all(getattr(eff.motion, a) == getattr(MotionConfig(), a) for a in ALPHAS)
    assert eff.slam == SlamConfig()


def test_sections_are_independent_models() -> None:
    cfg = RunConfig()
    assert isinstance(cfg.grid, GridConfig) and isinstance(cfg.slam, SlamConfig)
    other = RunConfig()
    other.grid.l_occ = 2.0
    assert cfg.grid.l_occ == GridConfig().l_occ  # default_factory: no shared section objects


def test_every_planner_is_built_named_and_documented() -> None:
    """Each name in PLANNERS builds a strategy, is spelt out in the CLI help, and an unknown
    name is refused with the choices listed."""
    from explore_slam import cli
    from explore_slam.config import PLANNERS, TREE_PLANNERS, RunConfig, check_planner
    from explore_slam.experiment import STRATEGIES, make_strategy

    assert set(STRATEGIES) == set(PLANNERS)
    assert cli.PLANNER_NAMES == ", ".join(PLANNERS)
    assert TREE_PLANNERS <= set(PLANNERS)
    for name in PLANNERS:
        cfg = RunConfig(world="tiny", planner=name, grid={"resolution_m": 0.1})
        assert make_strategy(cfg).name == name
    with pytest.raises(ConfigError, match="choose " + ", ".join(PLANNERS)):
        check_planner("astar")
    with pytest.raises(Exception, match="unknown planner 'astar'"):
        RunConfig(planner="astar")
