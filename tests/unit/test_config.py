"""Scenario files: packaged names, file paths, inheritance and clear errors."""

from __future__ import annotations

import dataclasses
import re

import pytest

from dadhil.config import builtin_scenarios, dump_scenario, load_scenario
from dadhil.errors import ConfigError


def test_builtin_scenarios_load():
    names = builtin_scenarios()
    assert {"paper", "step", "hanging"} <= set(names)
    for name in names:
        sc = load_scenario(name)
        assert sc.name == name
        assert sc.duration_s > 0


def test_paper_scenario_is_the_issue_one():
    sc = load_scenario("paper")
    assert sc.plant.orientation == "inverted"
    assert sc.reference.kind == "sine"
    assert sc.reference.amplitude_rad == 0.5 and sc.reference.frequency_hz == 0.5
    assert sc.plant.initial_angle_rad == 0.1
    assert [(e.time_s, e.torque_nm) for e in sc.disturbances] == [(5.0, 0.2)]
    assert sc.duration_s == 10.0
    # docs/design.md §2 defaults.
    assert sc.plant.backlash_half_gap_rad == 0.02
    assert sc.plant.mesh_stiffness_nm_rad == 2000.0
    assert sc.encoder.counts_per_rev == 2**14


def _write(tmp_path, text: str):
    path = tmp_path / "s.toml"
    path.write_text(text)
    return str(path)


def test_file_with_base_overrides_only_given_keys(tmp_path):
    path = _write(
        tmp_path, 'base = "paper"\nname = "mine"\n[plant]\nbacklash_half_gap_rad = 0.05\n'
    )
    sc = load_scenario(path)
    assert sc.name == "mine"
    assert sc.plant.backlash_half_gap_rad == 0.05
    assert sc.plant.mesh_stiffness_nm_rad == 2000.0
    assert sc.reference.amplitude_rad == 0.5


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        ("[plant]\nbacklash_gap = 0.1\n", r"unknown key plant\.backlash_gap"),
        ("wobble = 1\n", r"unknown key wobble"),
        ("[plant]\nmass_kg = 'heavy'\n", r"plant\.mass_kg = 'heavy': expected a number"),
        (
            "[encoder]\ncounts_per_rev = 1.5\n",
            r"encoder\.counts_per_rev = 1\.5: expected an integer",
        ),
        ("[plant]\nmesh_stiffness_nm_rad = -5\n", r"mesh_stiffness_nm_rad = -5\.0: out of range"),
        ("[plant]\norientation = 'sideways'\n", r"orientation = 'sideways': must be one of"),
        ("[controller]\nbias_nm = 0.7\n", r"bias_nm = 0\.7: must be below drive\.torque_limit_nm"),
        ("[controller]\nregulator_poles = [-1.0, 2.0]\n", r"regulator_poles"),
        ("[loop]\ncommand_delay_s = 0.005\n", r"command_delay_s"),
        ("[[disturbance]]\ntime_s = -1\n", r"disturbance\[0\]\.time_s = -1\.0: out of range"),
        ("duration_s = 0\n", r"duration_s"),
        ("[plant\n", r"invalid TOML"),
        ('base = "nope"\n', r"unknown scenario 'nope'"),
    ],
)
def test_bad_scenario_files_name_file_and_key(tmp_path, text, pattern):
    path = _write(tmp_path, 'base = "paper"\n' + text if not text.startswith("base") else text)
    with pytest.raises(ConfigError, match=pattern) as info:
        load_scenario(path)
    message = str(info.value)
    assert "\n" not in message
    if "unknown scenario" not in message:
        assert path in message


def test_missing_file_and_unknown_name():
    with pytest.raises(ConfigError, match="cannot read scenario file"):
        load_scenario("/nonexistent/x.toml")
    with pytest.raises(ConfigError, match="unknown scenario 'nosuch'"):
        load_scenario("nosuch")


def test_with_controller_validates():
    sc = load_scenario("paper")
    assert sc.with_controller(drive="single").controller.drive == "single"
    with pytest.raises(ConfigError, match="observer"):
        sc.with_controller(observer="magic")


def test_a_motor_side_angle_needs_the_odrive_profile_and_the_mean_the_dual_drive():
    paper = load_scenario("paper")
    assert paper.drive.angle_source == "load"
    odrive = paper.with_drive(profile="odrive", angle_source="motor")
    assert odrive.drive.angle_source == "motor"
    with pytest.raises(ConfigError, match=r"drive\.angle_source = 'motor': .*odrive profile") as e:
        paper.with_drive(angle_source="motor")
    assert e.value.key == "drive.angle_source"
    assert "--angle-source 'motor1'" in str(
        _raised(lambda: paper.with_drive(angle_source="motor1")).as_option("--angle-source")
    )
    with pytest.raises(ConfigError, match=r"drive\.angle_source = 'sideways': .*one of"):
        paper.with_drive(angle_source="sideways")


def test_the_mean_of_both_motors_is_refused_with_a_single_motor(tmp_path):
    text = '[drive]\nprofile = "odrive"\nangle_source = "{}"\n[controller]\ndrive = "single"\n'
    with pytest.raises(ConfigError, match=r"drive\.angle_source = 'motor': .*dual drive"):
        load_scenario(_write(tmp_path, text.format("motor")))
    assert load_scenario(_write(tmp_path, text.format("motor1"))).drive.angle_source == "motor1"


def _raised(fn) -> ConfigError:
    with pytest.raises(ConfigError) as e:
        fn()
    return e.value


def test_a_design_table_is_the_model_the_controller_is_designed_for(tmp_path):
    f = tmp_path / "mismatch.toml"
    f.write_text(
        'base = "paper"\n[plant]\nload_inertia_kg_m2 = 0.03\n'
        "[design.plant]\nload_inertia_kg_m2 = 0.02\n[design.loop]\ncommand_delay_s = 0.0005\n"
    )
    s = load_scenario(str(f))
    assert s.plant.load_inertia_kg_m2 == 0.03  # the truth
    model = s.for_design()
    assert model.plant.load_inertia_kg_m2 == 0.02 and model.loop.command_delay_s == 0.0005
    assert model.plant.gear_ratio == s.plant.gear_ratio  # the rest: the truth's
    assert load_scenario("paper").for_design() == load_scenario("paper")
    again = tmp_path / "again.toml"
    again.write_text(dump_scenario(s))
    assert load_scenario(str(again)).for_design() == dataclasses.replace(model, source=str(again))


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[design.controller]\nbias_nm = 0.1\n", "design.controller"),
        ("[design.plant]\nmass = 1\n", "design.plant.mass"),
        ("[design.loop]\ncommand_delay_s = -1\n", "design.loop.command_delay_s"),
        ("design = 3\n", "[design]"),
    ],
)
def test_a_bad_design_table_is_one_error_naming_the_key(tmp_path, text, needle):
    f = tmp_path / "bad.toml"
    f.write_text('base = "paper"\n' + text)
    with pytest.raises(ConfigError, match=re.escape(needle)):
        load_scenario(str(f))


def test_a_rate_option_is_told_as_the_option() -> None:
    paper = load_scenario("paper")
    assert paper.with_rate_option(None) is paper
    assert paper.with_rate_option(500).period_s == pytest.approx(0.002)
    with pytest.raises(ConfigError, match=r"^--rate 5.0: out of range, allowed \[10, 20000\]$"):
        paper.with_rate_option(5)
    with pytest.raises(ConfigError, match=r"^--rate 3000: .*not a whole number of plant steps"):
        paper.with_rate_option(3000)
