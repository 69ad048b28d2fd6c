from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from common.config import ConfigError, add_config_args, load_toml, resolve, to_toml
from coop.cli import build_parser, main


def _parse(argv, sections=("run", "learner", "zenoh")):
    p = argparse.ArgumentParser()
    add_config_args(p, list(sections))
    return p.parse_args(argv)


def test_defaults_are_baselines():
    c = resolve(["learner", "replay", "actor"])
    lc = c["learner"]
    assert (lc.hidden, lc.layers, lc.lr_actor, lc.batch_size, lc.gamma, lc.polyak, lc.action_l2) == (256, 3, 1e-3, 256, 0.98, 0.95, 1.0)
    assert c["replay"].replay_k == 4 and (c["actor"].noise_eps, c["actor"].random_eps) == (0.2, 0.3)


def test_flags_override_toml_override_defaults():
    toml = {"learner": {"batch_size": 128, "gamma": 0.9}, "total_env_steps": 777}
    c = resolve(["run", "learner"], _parse(["--batch-size", "64"]), toml)
    assert c["learner"].batch_size == 64 and c["learner"].gamma == 0.9 and c["run"].total_env_steps == 777


def test_errors_name_the_field():
    with pytest.raises(ConfigError, match="bogus"):
        resolve(["run"], None, {"bogus": 1})
    with pytest.raises(ConfigError, match="batch_size"):
        resolve(["learner"], None, {"batch_size": "big"})
    with pytest.raises(ConfigError, match="gamma"):
        resolve(["learner"], _parse(["--gamma", "1.5"]))
    with pytest.raises(ConfigError, match="mode"):
        resolve(["zenoh"], _parse(["--mode", "satellite"]))
    with pytest.raises(ConfigError, match="grasp_start_prob"):
        resolve(["actor"], None, {"grasp_start_prob": 1.5})
    with pytest.raises(ConfigError, match="precision"):
        resolve(["learner"], _parse(["--precision", "fp8"]))
    for bad in (-2, 65536):
        with pytest.raises(ConfigError, match="actor_id"):
            resolve(["actor"], None, {"actor_id": bad})
    with pytest.raises(ConfigError, match="weights_wait_s"):
        resolve(["actor"], _parse(["--weights-wait-s", "-1"], ("actor",)))
    assert resolve(["actor"])["actor"].actor_id == -1  # not given: derived at start (`coop train` passes 0..N-1)


def test_grasp_start_needs_a_robosuite_lift_task():
    with pytest.raises(ConfigError, match="grasp_start_prob.*FetchPush"):
        resolve(["env", "actor"], None, {"env": "FetchPush-v4", "grasp_start_prob": 0.5})
    for env in ("robosuite:Lift", "robosuite:TwoArmLift"):
        c = resolve(["env", "actor"], None, {"env": env, "grasp_start_prob": 0.5})
        assert c["actor"].grasp_start_prob == 0.5


def test_held_arms_flag_toml_and_env_options():
    """`held_arms` is a `--held-arms` flag and a TOML key; env_options() passes it to make_env as a tuple of ints
    (absent when empty); malformed lists, duplicates and Fetch envs are errors naming the field."""
    c = resolve(["env"], _parse(["--env", "robosuite:TwoArmLift", "--held-arms", "1"], sections=("env",)))
    assert c["env"].env_options() == {"held_arms": (1,)}
    c = resolve(["env"], None, {"env": {"env": "robosuite:TwoArmLift", "held_arms": " 1, 0 "}})
    assert c["env"].env_options()["held_arms"] == (1, 0)
    assert "held_arms" not in resolve(["env"], None, {"env": "robosuite:TwoArmLift"})["env"].env_options()
    for bad in ("1,1", "one", "1,,2", "-1"):
        with pytest.raises(ConfigError, match="^held_arms"):
            resolve(["env"], None, {"env": "robosuite:TwoArmLift", "held_arms": bad})
    with pytest.raises(ConfigError, match="^held_arms.*FetchPush"):
        resolve(["env"], None, {"env": "FetchPush-v4", "held_arms": "0"})
    with pytest.raises(ConfigError, match="^held_arms"):
        resolve(["env"], None, {"env": "robosuite:TwoArmLift", "held_arms": 1})  # a TOML int, not a string


def test_resolved_config_round_trips_through_toml(tmp_path):
    from common.compat import tomllib

    c = resolve(["run", "env", "zenoh", "actor", "replay", "learner"])
    text = to_toml(c)
    again = resolve(["run", "env", "zenoh", "actor", "replay", "learner"], None, tomllib.loads(text))
    assert again == c


def test_cli_bad_flag_value_exits_2_naming_field(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["train", "--total-env-steps", "-5", "--run-dir", str(tmp_path)])
    assert e.value.code == 2
    assert "total_env_steps" in capsys.readouterr().err


def test_every_subcommand_has_help():
    parser = build_parser()
    for cmd in ("train", "replay", "learner", "actor", "router"):
        with pytest.raises(SystemExit) as e:
            parser.parse_args([cmd, "--help"])
        assert e.value.code == 0


def test_deploy_configs_resolve():
    """Every example config in deploy/ is valid for `coop train` (unknown keys or bad values would name the field)."""
    from pathlib import Path

    from common.config import load_toml
    from coop.cli import COMPONENT_SECTIONS

    root = Path(__file__).resolve().parents[2]
    paths = sorted(root.glob("deploy/*.toml")) + sorted(root.glob("benchmarks/recipes/*.toml"))
    assert paths
    for path in paths:
        resolve(COMPONENT_SECTIONS["train"], None, load_toml(path))


def test_the_fetchpush_recipes_differ_from_the_previous_one_in_what_they_say_only():
    """The FetchPush protocol compares recipes on the same seeds, so each differs from the recipe before it in its
    named changes only: fetch_push_reference_order.toml is the recipe of 2026-12-19 with the reference's normaliser
    and update order, fetch_push_norm_episodes.toml the normaliser alone (to tell the two apart); the deploy recipe
    is the third run's (fetch_push_n_step3.toml: the reference-order one with 3-step returns) with 2 hidden layers,
    fetch_push_layers2.toml the deploy recipe as the fourth run ran it (the protocol cuts a candidate's budget to stop
    a losing seed sooner), and fetch_push_policy_delay2.toml the third run's recipe with TD3's delayed policy
    updates."""
    from pathlib import Path

    from common.config import load_toml

    recipes = Path(__file__).resolve().parents[2] / "benchmarks" / "recipes"
    previous = load_toml(recipes / "fetch_push_2026-12-19.toml")
    refo = load_toml(recipes / "fetch_push_reference_order.toml")
    assert refo["learner"].pop("normalizer_source") == "episodes" and refo["learner"].pop("parallel_update") is True
    assert refo == previous
    norm = load_toml(recipes / "fetch_push_norm_episodes.toml")
    assert norm["learner"].pop("normalizer_source") == "episodes"
    assert norm == previous
    deploy = load_toml(recipes.parents[1] / "deploy" / "fetch_push.toml")
    budget = deploy["run"]["total_env_steps"]

    def at_deploy_budget(recipe: dict) -> dict:
        assert recipe["run"].pop("total_env_steps") < budget  # the protocol ran it with a shorter budget
        recipe["run"]["total_env_steps"] = budget
        return recipe

    layers2 = at_deploy_budget(load_toml(recipes / "fetch_push_layers2.toml"))
    assert layers2 == deploy  # the deploy recipe as the protocol's fourth run ran it
    assert deploy["learner"].pop("layers") == 2
    n3 = at_deploy_budget(load_toml(recipes / "fetch_push_n_step3.toml"))
    assert n3 == deploy  # the third run's: 3 hidden layers
    delayed = at_deploy_budget(load_toml(recipes / "fetch_push_policy_delay2.toml"))
    assert delayed["learner"].pop("policy_delay") == 2
    assert delayed == n3  # the delayed-policy screen: the third run's recipe with policy_delay 2
    assert n3["learner"].pop("n_step") == 3
    assert n3 == load_toml(recipes / "fetch_push_reference_order.toml")
    # FetchPickAndPlace: the deploy recipe is the 2-layer candidate as screened (its budget aside); the n-step
    # candidate is the 3-layer recipe before it with the FetchPush protocol's three changes
    pick = load_toml(recipes.parents[1] / "deploy" / "fetch_pick_and_place.toml")
    budget_pick = pick["run"].pop("total_env_steps")
    layers2_pick = load_toml(recipes / "fetch_pick_and_place_layers2.toml")
    assert layers2_pick["run"].pop("total_env_steps") < budget_pick
    assert layers2_pick == pick
    assert pick["learner"].pop("layers") == 2
    cand = load_toml(recipes / "fetch_pick_and_place_n_step3.toml")
    assert cand["run"].pop("total_env_steps") < budget_pick
    for key, value in (("normalizer_source", "episodes"), ("parallel_update", True), ("n_step", 3)):
        assert cand["learner"].pop(key) == value
    assert cand == pick


def test_replay_request_limits_come_from_the_learner_config():
    both = resolve(["replay", "learner"], None, {"learner": {"batch_size": 512, "prefetch": 3}, "replay": {"batches_per_reply": 4}})
    rc = both["replay"]
    assert (rc.max_batch_size, rc.max_batches_per_request, rc.max_pending_requests) == (512, 4, 6)
    # the replay process alone reads them from the run's TOML (coop train passes it config.toml)
    alone = resolve(["replay"], None, {"learner": {"batch_size": 128}})["replay"]
    assert alone.max_batch_size == 128 and alone.max_pending_requests == 8
    assert resolve(["replay"], None, {})["replay"].max_batch_size == 256  # the learner's default
    with pytest.raises(ConfigError, match="max_batch_size"):
        resolve(["replay", "learner"], None, {"learner": {"batch_size": 512}, "replay": {"max_batch_size": 256}})


def test_exploration_by_actor_pairs_and_errors():
    c = resolve(["actor"], toml={"actor": {"exploration_by_actor": "0.2:0.3, 0.05:0.02"}})["actor"]
    assert c.exploration_pairs() == ((0.2, 0.3), (0.05, 0.02))
    assert [c.exploration_for(i) for i in (0, 1, 2, 1025)] == [(0.2, 0.3), (0.05, 0.02), (0.2, 0.3), (0.05, 0.02)]
    plain = resolve(["actor"], toml={"actor": {"noise_eps": 0.1, "random_eps": 0.0}})["actor"]
    assert plain.exploration_pairs() == () and plain.exploration_for(7) == (0.1, 0.0)
    for bad in ("0.2", "0.2:x", "0.2:0.3:0.1", "-0.1:0.3", "0.2:1.5", "0.2:0.3,", "nan:0.1"):
        with pytest.raises(ConfigError, match="exploration_by_actor"):
            resolve(["actor"], toml={"actor": {"exploration_by_actor": bad}})


@pytest.mark.parametrize("recipe", sorted(p.name for p in (Path(__file__).resolve().parents[2] / "deploy").glob("*.toml")))
def test_every_deploy_recipe_resolves(recipe):
    """Each recipe in deploy/ is a valid config for every component (a typo or a key that moved would name itself)."""
    toml = load_toml(Path(__file__).resolve().parents[2] / "deploy" / recipe)
    cfgs = resolve(["run", "env", "actor", "replay", "learner"], toml=toml)
    assert cfgs["env"].env


def test_code_version_names_the_checkouts_commit():
    """`coop train` records the code a run was launched with in its config.toml ([run] code_version): this
    checkout's HEAD commit, '+dirty' while tracked files differ from it."""
    import re
    import subprocess

    from coop.launcher import code_version

    version = code_version()
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                          cwd=Path(__file__).resolve().parents[2]).stdout.strip()
    assert re.fullmatch(r"[0-9a-f]{40}(\+dirty)?", version) and version.startswith(head)


def test_robosuite_step_flag_reaches_the_env_options_and_names_bad_values():
    """`--robosuite-step` (EnvConfig.robosuite_step): 'fast' is the default and is not passed (make_env's default),
    'native' is passed to robosuite envs; another value, or 'native' for a Fetch env, is an error naming the field."""
    from common.config import ConfigError, EnvConfig

    assert "robosuite_step" not in EnvConfig(env="robosuite:TwoArmLift").env_options()
    native = EnvConfig(env="robosuite:TwoArmLift", robosuite_step="native")
    native.validate()
    assert native.env_options()["robosuite_step"] == "native"
    c = resolve(["env"], _parse(["--env", "robosuite:Lift", "--robosuite-step", "native"], sections=("env",)))
    assert c["env"].env_options() == {"robosuite_step": "native"}
    for bad in (EnvConfig(env="robosuite:Lift", robosuite_step="quick"),
                EnvConfig(env="FetchReach-v4", robosuite_step="native")):
        with pytest.raises(ConfigError, match="robosuite_step"):
            bad.validate()


def test_every_flag_belongs_to_one_section_and_shared_names_carry_the_prefix():
    """No two sections share an unprefixed flag: `[actor] stats_every_s` and `[replay] stats_every_s` are
    --actor-stats-every-s and --replay-stats-every-s, and each changes only its own section."""
    import dataclasses

    from common.config import SECTIONS, flag_name, shared_field_names
    from coop.cli import COMPONENT_SECTIONS, build_parser

    assert "stats_every_s" in shared_field_names()
    flags: dict[str, str] = {}
    for sec, cls in SECTIONS.items():
        for f in dataclasses.fields(cls):
            flag = flag_name(sec, f.name)
            assert flag not in flags, f"{flag}: in [{flags.get(flag)}] and [{sec}]"
            flags[flag] = sec
    assert "--stats-every-s" not in flags
    parser = build_parser()
    args = parser.parse_args(["train", "--actor-stats-every-s", "0.5", "--replay-stats-every-s", "2"])
    cfgs = resolve(COMPONENT_SECTIONS["train"], args, {})
    assert (cfgs["actor"].stats_every_s, cfgs["replay"].stats_every_s) == (0.5, 2.0)
    with pytest.raises(SystemExit):
        parser.parse_args(["train", "--stats-every-s", "0.5"])


def test_a_toml_key_goes_to_its_own_table_only_and_a_wrong_table_is_named():
    cfgs = resolve(["actor", "replay"], None, {"actor": {"stats_every_s": 0.25}})
    assert (cfgs["actor"].stats_every_s, cfgs["replay"].stats_every_s) == (0.25, 1.0)
    with pytest.raises(ConfigError, match=r"^\[actor\] batch_size: unknown key of table \[actor\] \(it belongs to \[learner\]\)"):
        resolve(["actor"], None, {"actor": {"batch_size": 64}})
    with pytest.raises(ConfigError, match=r"^\[learnr\]: unknown table"):
        resolve(["learner"], None, {"learnr": {"batch_size": 64}})
    with pytest.raises(ConfigError, match=r"^stats_every_s: a field of \[actor\] and \[replay\]"):
        resolve(["actor"], None, {"stats_every_s": 0.5})
    assert resolve(["learner"], None, {"batch_size": 64})["learner"].batch_size == 64  # one owner: taken as its


def test_every_toml_in_the_repository_resolves():
    """Recipes, deploy files and kept run configs use each key under its own table."""
    from pathlib import Path

    from common.config import SECTIONS, load_toml

    repo = Path(__file__).resolve().parents[2]
    paths = [p for d in ("deploy", "benchmarks", "docs") for p in (repo / d).rglob("*.toml")]
    assert len(paths) >= 5
    for path in paths:
        data = load_toml(path)
        if not set(data) & set(SECTIONS):
            continue  # not a coop config (e.g. a tool's own file)
        try:
            resolve([s for s in SECTIONS if s in data], None, data)
        except ConfigError as e:
            raise AssertionError(f"{path.relative_to(repo)}: {e}") from None
