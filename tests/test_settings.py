"""One configuration schema (deploy/settings.py): a scenario file, `run --set` and an
experiment grid name settings the same way and end in the same mission."""

from __future__ import annotations

import subprocess
import sys

import pytest

from antiflock_agents.errors import ConfigError
from antiflock_agents.mission import MissionSpec
from deploy.experiment import load_experiment
from deploy.scenario import load_scenario
from deploy.settings import ALIASES, SETTINGS, apply_settings, canonical, parse_text


def test_every_alias_names_a_setting_and_every_parameter_is_settable():
    assert all(target in SETTINGS for target in ALIASES.values())
    from antiflock_agents.params import Params

    for name in Params.names():
        assert canonical(name).name == f"params.{name}" == canonical(f"params.{name}").name
    with pytest.raises(ConfigError, match=r"radio\.rnage: not a setting"):
        canonical("radio.rnage")


@pytest.mark.parametrize("toml, sets, grid", [
    ('[radio]\nrange = 300.0\n', ["radio.range=300"], '"radio.range" = [300.0]'),
    ('[mission]\nduration = 70.0\n', ["duration=70"], 'duration = [70.0]'),
    ('[params]\nk_s = 0.6\n', ["k_s=0.6"], '"params.k_s" = [0.6]'),
    ('[radio]\nlatency = "200ms"\nbandwidth = 64000\n', ["radio.latency=200ms", "radio.bandwidth=64000"],
     '"radio.latency" = ["200ms"]\n"radio.bandwidth" = [64000]'),
    ('[mission]\nstop_coverage = false\n', ["stop_coverage=off"], 'stop_coverage = [false]'),
])
def test_a_scenario_file_set_and_a_grid_mean_the_same(tmp_path, toml, sets, grid):
    (tmp_path / "s.toml").write_text(toml)
    from_file = load_scenario(tmp_path / "s.toml").spec
    from_set = apply_settings(MissionSpec(name="s"), [tuple(kv.split("=", 1)) for kv in sets], parse=parse_text)
    (tmp_path / "base.toml").write_text("")
    (tmp_path / "e.toml").write_text(f'scenarios = ["base.toml"]\nseeds = [1]\n[grid]\n{grid}\n')
    exp = load_experiment(tmp_path / "e.toml")
    from deploy.experiment import job_spec

    from_grid = job_spec(exp.jobs[0])
    for spec in (from_set, from_grid):
        assert spec.params == from_file.params and spec.radio == from_file.radio
        assert (spec.duration_s, spec.stop_coverage) == (from_file.duration_s, from_file.stop_coverage)


def test_the_radio_range_of_an_event_is_the_mediums_own(tmp_path):
    (tmp_path / "s.toml").write_text('[[events]]\nat = 10.0\nkind = "radio"\nrange = 250.0\n')
    spec = load_scenario(tmp_path / "s.toml").spec
    assert spec.events[0].radio == {"range_m": 250.0} and spec.params.Rc == 400.0


def test_run_set_names_the_setting_in_one_line(tmp_path):
    for bad, words in (("radio.range=-3", "radio.range: must be > 0"), ("nonsense=1", "nonsense: not a setting"),
                       ("radio.loss=2", "radio.loss: must be <= 1"), ("area=10x", "area: must be two numbers")):
        proc = subprocess.run([sys.executable, "-m", "deploy.cli", "run", "--engine", "inproc", "--set", bad,
                               "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2 and words in proc.stderr, proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1 and not (tmp_path / "o").exists()
