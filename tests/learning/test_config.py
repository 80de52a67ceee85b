"""Configuration: defaults, YAML round trip, overrides, and clean failures naming the key."""

from __future__ import annotations

import dataclasses

import pytest

from hgrasp_torch.exceptions import ConfigError
from hgrasp_torch.learning.config import (
    LearnConfig,
    config_differences,
    config_from_dict,
    config_from_store,
    config_to_dict,
    dump_config,
    load_config,
    stored_mapping,
)


def test_defaults_are_the_paper_setup():
    cfg = load_config(None)
    assert cfg == LearnConfig()
    assert (cfg.policy.method, cfg.acquisition.name, cfg.trials) == ("reps", "ucb", 400)
    assert cfg.policy.kl_bound == 0.3 and cfg.acquisition.epsilon == 0.05
    assert cfg.env.objects == "training" and cfg.perception.fingers == ("thumb", "index")


def test_yaml_round_trip(tmp_path):
    cfg = load_config(None, ["policy.method=rwr", "acquisition.name=ExpectedImprovement",
                             "env.objects=[a.urdf, b.obj]", "collision.enabled=true",
                             "collision.weight=2.5", "seed=7", "trials=12"])
    path = tmp_path / "c.yaml"
    path.write_text(dump_config(cfg))
    back = load_config(path)
    assert back == cfg
    assert back.env.objects == ("a.urdf", "b.obj")
    assert isinstance(back.collision.weight, float) and back.seed == 7
    # every field of the tree survives (the dict form covers all of them)
    assert config_from_dict(config_to_dict(cfg)) == cfg


def test_overrides_after_file(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("policy:\n  method: rwr\n  window: 30\ntrials: 50\n")
    cfg = load_config(path, ["trials=5", "policy.window=8"])
    assert (cfg.policy.method, cfg.policy.window, cfg.trials) == ("rwr", 8, 5)


def test_int_is_accepted_for_float_but_not_bool_for_int():
    assert load_config(None, ["acquisition.beta=2"]).acquisition.beta == 2.0
    with pytest.raises(ConfigError, match="trials"):
        load_config(None, ["trials=true"])


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("policy.methd=reps", "policy.methd"),
        ("policy.method=ppo", "policy.method"),
        ("policy.kl_bound=0", "policy.kl_bound"),
        ("policy.kl_bound=-1", "policy.kl_bound"),
        ("acquisition.epsilon=1.5", "acquisition.epsilon"),
        ("acquisition.name=NotAnAcquisition", "acquisition.name"),
        ("perception.num_candidates=0", "perception.num_candidates"),
        ("perception.fingers=[thumb, pinky]", "perception.fingers"),
        ("trials=ten", "trials"),
        ("env.objects=3", "env.objects"),
        ("policy=3", "policy"),
        ("seed=-1", "seed"),
        ("acquisition.beta=.nan", "acquisition.beta"),
    ],
)
def test_bad_values_name_the_key(override, key):
    with pytest.raises(ConfigError) as err:
        load_config(None, [override])
    msg = str(err.value)
    assert key in msg and "\n" not in msg


def test_botorch_names_are_accepted():
    for name in ("ucb", "epsilon_greedy", "ei", "logei", "pi", "ProbabilityOfImprovement",
                 "LogExpectedImprovement"):
        assert load_config(None, [f"acquisition.name={name}"]).acquisition.name == name


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("policy: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)
    top = tmp_path / "list.yaml"
    top.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(top)
    with pytest.raises(ConfigError, match="key.path=value"):
        load_config(None, ["trials"])


def test_config_is_frozen():
    cfg = LearnConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.trials = 3  # type: ignore[misc]


def test_experiment_configs_load():
    import pathlib

    root = pathlib.Path(__file__).resolve().parents[2] / "experiments"
    files = sorted(root.glob("*.yaml"))
    assert files, "experiments/*.yaml are missing"
    names = {p.stem for p in files}
    for expected in ("default", "fig4_reps_ucb", "fig4_rwr_ucb", "fig4_reps_eps", "fig4_rwr_eps",
                     "fig5_reps_ucb_coll", "fig5_reps_eps_coll", "table1_eval"):
        assert expected in names
    for p in files:
        load_config(p)
    assert load_config(root / "fig4_rwr_eps.yaml").policy.method == "rwr"
    assert load_config(root / "fig4_rwr_eps.yaml").acquisition.name == "epsilon_greedy"
    # Fig. 5 is Fig. 4's configuration with the collision cost, on Fig. 4's scenes
    coll = load_config(root / "fig5_reps_ucb_coll.yaml")
    assert config_differences(coll, LearnConfig()) == {"collision.enabled": (True, False)}
    clutter = load_config(root / "clutter_reps_ucb_coll.yaml")
    assert clutter.collision.enabled and clutter.env.obstacles
    # the main job's file says what the built-in defaults are
    assert dataclasses.replace(load_config(root / "default.yaml"), name="run") == LearnConfig()
    # the Fig. 4 configurations differ from the defaults only where their names say
    ucb = load_config(root / "fig4_reps_ucb.yaml")
    assert dataclasses.replace(ucb, name="run") == LearnConfig()
    own = load_config(root / "own_type_given.yaml")
    assert own.diagnostic.own_type_given and own.trials == 200


def test_limit_threads_caps_torch_and_every_blas_pool():
    import torch
    from threadpoolctl import threadpool_info

    from hgrasp_torch.learning.run import limit_threads

    try:
        limit_threads(2)
        assert torch.get_num_threads() == 2
        pools = threadpool_info()
        assert any(p["internal_api"] == "openblas" for p in pools)
        assert all(p["num_threads"] == 2 for p in pools)
    finally:
        limit_threads(1)
    assert torch.get_num_threads() == 1
    assert all(p["num_threads"] == 1 for p in threadpool_info())


def test_a_stored_configuration_without_a_later_key_keeps_what_its_run_did():
    # a run stored before policy.trend existed ran without a trend
    old = "name: old\npolicy:\n  method: reps\n"
    assert config_from_store(old).policy.trend == "none"
    assert config_from_store("name: older\n").policy.trend == "none"
    assert stored_mapping(old)["policy"] == {"method": "reps", "trend": "none"}
    # a run stored with the key keeps its value; new runs get today's default
    assert config_from_store(dump_config(LearnConfig())).policy.trend == "descriptors"
    assert LearnConfig().policy.trend == "descriptors"
    with pytest.raises(ConfigError):
        config_from_store("- a list\n")
