"""Sweep specs: one error line naming the key; samples that depend on (seed, index) only."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from dadhil.app.cli import main
from dadhil.config import load_scenario
from dadhil.control.sweepspec import (
    DEFAULT_SPEC,
    draw_samples,
    load_spec,
    parse_spec,
    truth_scenario,
)
from dadhil.errors import ConfigError


@pytest.fixture(scope="module")
def paper():
    return load_scenario("paper")


def spec_text(samples: int = 20, seed: int = 7, extra: str = "") -> str:
    return f"""
samples = {samples}
seed = {seed}
designs = ["scenario", "best"]
[vary."plant.load_inertia_kg_m2"]
dist = "uniform"
relative = [0.7, 1.3]
[vary."plant.backlash_half_gap_rad"]
dist = "log_uniform"
relative = [0.5, 2.0]
[vary."loop.command_delay_s"]
dist = "uniform"
absolute = [0.0003, 0.001]
[vary."disturbance[0].torque_nm"]
dist = "normal"
relative_sd = 0.25
{extra}"""


def test_the_default_spec_is_valid_for_every_design_of_paper(paper) -> None:
    spec = load_spec(None, paper)
    assert spec.samples == 400 and spec.designs == ("scenario", "best")
    assert "plant.mesh_stiffness_nm_rad" in spec.keys and "encoder.noise_rad" in spec.keys
    assert spec.text == DEFAULT_SPEC


def test_a_sample_depends_on_seed_and_index_only(paper) -> None:
    many = draw_samples(parse_spec(spec_text(20), "s", paper), paper)
    few = draw_samples(parse_spec(spec_text(5), "s", paper), paper)
    assert few == many[:5]
    other = draw_samples(parse_spec(spec_text(5, seed=8), "s", paper), paper)
    assert all(a.values != b.values and a.seed != b.seed for a, b in zip(few, other, strict=True))
    assert len({s.values for s in many}) == 20  # or every sample is the same plant


def test_values_follow_their_distributions(paper) -> None:
    spec = parse_spec(spec_text(400), "s", paper)
    samples = draw_samples(spec, paper)
    v = np.array([s.values for s in samples])
    inertia, gap, delay, load = v.T
    assert inertia.min() >= 0.7 * 0.02 and inertia.max() <= 1.3 * 0.02
    assert gap.min() >= 0.01 and gap.max() <= 0.04
    # log-uniform: the median is the geometric mean of the ends, not their mean
    assert abs(np.median(gap) - 0.02) < 0.002
    assert delay.min() >= 0.0003 and delay.max() <= 0.001
    assert abs(load.mean() - 0.2) < 0.01 and abs(load.std() - 0.05) < 0.01


def test_a_normal_is_truncated_to_what_the_key_allows(paper) -> None:
    text = """
samples = 300
[vary."plant.mesh_stiffness_nm_rad"]
dist = "normal"
relative_sd = 1.0
"""
    values = [s.values[0] for s in draw_samples(parse_spec(text, "s", paper), paper)]
    assert min(values) > 0.0  # a stiffness must be > 0: negative draws are drawn again
    assert sum(v < 1000.0 for v in values) > 30  # yet the lower tail is there


def test_a_grid_is_the_product_of_its_points(paper) -> None:
    text = """
method = "grid"
[vary."plant.backlash_half_gap_rad"]
dist = "log_uniform"
relative = [0.5, 2.0]
points = 3
[vary."drive.current_lag_s"]
dist = "uniform"
absolute = [0.0, 0.001]
points = 2
"""
    spec = parse_spec(text, "s", paper)
    values = [s.values for s in draw_samples(spec, paper)]
    assert spec.samples == 6
    expected = [(a, b) for a in (0.01, 0.02, 0.04) for b in (0.0, 0.001)]
    assert [v[1] for v in values] == [b for _, b in expected]
    assert [v[0] for v in values] == pytest.approx([a for a, _ in expected], rel=1e-12)


def test_the_truth_scenario_carries_the_sample(paper) -> None:
    spec = parse_spec(spec_text(3), "s", paper)
    sample = draw_samples(spec, paper)[2]
    truth = truth_scenario(paper, spec, sample)
    assert truth.plant.load_inertia_kg_m2 == sample.values[0]
    assert truth.plant.backlash_half_gap_rad == sample.values[1]
    assert truth.loop.command_delay_s == sample.values[2]
    assert truth.disturbances[0].torque_nm == sample.values[3]
    assert truth.seed == sample.seed
    assert truth.controller == paper.controller and truth.reference == paper.reference


BAD = [
    (
        'samples = 0\n[vary."plant.mass_kg"]\ndist = "uniform"\nrelative = [0.9, 1.1]\n',
        "samples = 0: expected a whole number in [1, 1000000]",
    ),
    (
        'samples = 5\n[vary."plant.mas_kg"]\ndist = "uniform"\nrelative = [0.9, 1.1]\n',
        "unknown parameter vary.plant.mas_kg",
    ),
    (
        'samples = 5\n[vary."plant.mass_kg"]\ndist = "uniform"\nrelative = [1.1, 0.9]\n',
        "vary.plant.mass_kg.relative = [1.1, 0.9]: negative width (high < low)",
    ),
    (
        'samples = 5\n[vary."plant.mass_kg"]\ndist = "normal"\nrelative_sd = -0.1\n',
        "vary.plant.mass_kg.relative_sd = -0.1: expected a standard deviation >= 0",
    ),
    (
        'samples = 5\n[vary."encoder.noise_rad"]\ndist = "uniform"\nrelative = [0.5, 2]\n',
        "the nominal value is 0",
    ),
    (
        'samples = 5\n[vary."plant.backlash_half_gap_rad"]\ndist = "uniform"\nrelative = [1, 30]\n',
        "gives plant.backlash_half_gap_rad = 0.6, outside its allowed [0, 0.5]",
    ),
    (
        'samples = 5\n[vary."loop.command_delay_s"]\ndist = "uniform"\nabsolute = [0, 0.002]\n',
        "at most one control period",
    ),
    (
        'samples = 5\n[vary."drive.current_lag_s"]\ndist = "log_uniform"\nabsolute = [0, 0.001]\n',
        "log_uniform needs values > 0",
    ),
    (
        'samples = 5\ndesigns = ["scenario", "lqr"]\n[vary."plant.mass_kg"]\ndist = "uniform"\n'
        "relative = [0.9, 1.1]\n",
        "designs = ['scenario', 'lqr']: expected a list of distinct names",
    ),
    ('samples = 5\nsample = 3\n[vary."plant.mass_kg"]\n', "unknown key sample"),
    ("samples = 5\n", "vary: expected at least one"),
]


@pytest.mark.parametrize(("text", "message"), BAD)
def test_a_bad_spec_is_one_error_naming_the_key(paper, text: str, message: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_spec(text, "bad.toml", paper)
    line = str(info.value)
    assert line.startswith("bad.toml: ") and message in line and "\n" not in line


def test_the_command_line_says_it_in_one_line_and_exits_2(tmp_path: Path, capsys) -> None:
    spec = tmp_path / "bad.toml"
    spec.write_text(BAD[2][0])
    code = main(["sweep", "--spec", str(spec), "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and err.startswith(f"dadhil: error: {spec}: ")
    assert "negative width" in err
    assert not (tmp_path / "out").exists()  # refused before anything ran or was written


def test_a_sample_that_is_the_nominal_plant_reads_as_such(paper) -> None:
    text = 'samples = 2\n[vary."plant.mass_kg"]\ndist = "uniform"\nrelative = [1.0, 1.0]\n'
    spec = parse_spec(text, "s", paper)
    truth = truth_scenario(paper, spec, draw_samples(spec, paper)[0])
    assert truth.plant == paper.plant  # a zero width is allowed: the key is fixed
    assert math.isclose(spec.vary[0].bounds(0.2)[0], 0.2)
