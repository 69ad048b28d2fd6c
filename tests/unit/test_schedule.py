"""The recipe schedule (common.schedule): parsing with errors that name the phase and key, and the settings in
effect at an env step."""

from __future__ import annotations

import pytest

from common.config import ConfigError, resolve
from common.schedule import (
    Phase,
    ScheduleError,
    describe_change,
    keys_used,
    parse_schedule,
    phase_at,
    settings_at,
)

TEXT = "326k: noise_eps=0.1, random_eps=0.1, lr_actor=5e-4, lr_critic=5e-4; 400000: grasp_start_prob=0.2"


def test_parse_reads_phases_in_order_with_k_and_m_suffixes():
    phases = parse_schedule(TEXT)
    assert phases == (
        Phase(326_000, (("noise_eps", 0.1), ("random_eps", 0.1), ("lr_actor", 5e-4), ("lr_critic", 5e-4))),
        Phase(400_000, (("grasp_start_prob", 0.2),)),
    )
    assert parse_schedule("1.5M: noise_eps=0") == (Phase(1_500_000, (("noise_eps", 0.0),)),)
    assert parse_schedule("") == () and parse_schedule(" ; ") == ()
    assert keys_used(phases) == {"noise_eps", "random_eps", "lr_actor", "lr_critic", "grasp_start_prob"}


def test_settings_carry_into_later_phases_and_later_phases_win():
    phases = parse_schedule("100: noise_eps=0.1, lr_actor=1e-4; 200: noise_eps=0.05")
    assert phase_at(phases, 99) == 0 and settings_at(phases, 99) == {}
    assert phase_at(phases, 100) == 1 and settings_at(phases, 100) == {"noise_eps": 0.1, "lr_actor": 1e-4}
    assert settings_at(phases, 250) == {"noise_eps": 0.05, "lr_actor": 1e-4}
    assert settings_at(phases, 250, "actor") == {"noise_eps": 0.05}
    assert settings_at(phases, 250, "learner") == {"lr_actor": 1e-4}


@pytest.mark.parametrize(
    "text, names",
    [
        ("abc: noise_eps=0.1", "phase 1.*not a number"),
        ("1000 noise_eps=0.1", "phase 1.*ENV_STEPS"),
        ("1000: noise=0.1", "phase 1.*unknown key 'noise'"),
        ("1000: noise_eps=-0.1", "phase 1.*noise_eps must be >= 0"),
        ("1000: random_eps=1.5", "phase 1.*random_eps must be in \\[0, 1\\]"),
        ("1000: lr_actor=0", "phase 1.*lr_actor must be > 0"),
        ("1000: lr_critic=nan", "phase 1.*lr_critic must be > 0"),
        ("1000: noise_eps=x", "phase 1.*noise_eps='x' is not a number"),
        ("1000: noise_eps=0.1, noise_eps=0.2", "phase 1.*given twice"),
        ("1000: noise_eps=0.1; 1000: random_eps=0", "phase 2.*not after phase 1"),
        ("1000:", "phase 1.*no settings"),
        ("1.5: noise_eps=0.1", "phase 1.*whole number"),
    ],
)
def test_malformed_schedules_name_the_phase_and_key(text, names):
    with pytest.raises(ScheduleError, match=names):
        parse_schedule(text)


def test_describe_change_names_effective_values():
    base = {"noise_eps": 0.2, "lr_actor": 1e-3}
    assert describe_change({}, {"noise_eps": 0.1}, base) == "noise_eps 0.2 -> 0.1"
    assert describe_change({"noise_eps": 0.1}, {"noise_eps": 0.1}, base) == ""
    assert describe_change({"lr_actor": 5e-4}, {}, base) == "lr_actor 0.0005 -> 0.001"  # back to the base


def test_config_checks_the_schedule_against_the_env_and_exploration():
    ok = resolve(["run", "env", "actor"], toml={"run": {"schedule": TEXT}, "env": {"env": "robosuite:TwoArmLift"}})
    assert len(ok["run"].phases()) == 2
    with pytest.raises(ConfigError, match="schedule: phase 1.*unknown key"):
        resolve(["run"], toml={"run": {"schedule": "10: foo=1"}})
    with pytest.raises(ConfigError, match="schedule: grasp_start_prob: only .* not FetchReach-v4"):
        resolve(["run", "env", "actor"], toml={"run": {"schedule": "10: grasp_start_prob=0.2"},
                                               "env": {"env": "FetchReach-v4"}})
    with pytest.raises(ConfigError, match="exploration-by-actor"):
        resolve(["run", "env", "actor"], toml={"run": {"schedule": "10: noise_eps=0.1"}, "env": {"env": "FetchReach-v4"},
                                               "actor": {"exploration_by_actor": "0.2:0.3,0.05:0"}})


def test_a_follower_reports_each_phase_once_with_its_change_and_start():
    from common.schedule import ScheduleFollower

    f = ScheduleFollower(parse_schedule("100: noise_eps=0.1; 200: lr_actor=5e-4, noise_eps=0.05"), "actor",
                         {"noise_eps": 0.2, "random_eps": 0.3})
    assert f.step(50) is None and f.effective() == {"noise_eps": 0.2, "random_eps": 0.3}
    assert f.step(120) == (1, {"noise_eps": 0.1}, "noise_eps 0.2 -> 0.1", 100)
    assert f.step(150) is None
    phase, settings, change, at = f.step(250)  # lr_actor belongs to the learner: not this component's
    assert (phase, settings, change, at) == (2, {"noise_eps": 0.05}, "noise_eps 0.1 -> 0.05", 200)
    assert f.effective() == {"noise_eps": 0.05, "random_eps": 0.3}
