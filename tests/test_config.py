"""Presets hold the published settings (paper §4.1–4.3; paper Appendix C); overrides are checked; every
resolved config of the built-ins is the recorded one (tests/data/resolved_configs.json)."""

import json
from pathlib import Path

import pytest

from sfl_cli import config as configuration, plugins
from sfl_cli.errors import SflError

RECORD = Path(__file__).resolve().parent / "data" / "resolved_configs.json"


def resolved_configs() -> str:
    """Every built-in env × method × preset as JSON: its resolved config, or the SflError that refuses it."""
    configs = {}
    for env in plugins.ENVS.built_in:
        for method in plugins.CURRICULA.built_in:
            for preset in configuration.PRESETS:
                try:
                    configs[f"{env} {method} {preset}"] = configuration.resolve(env, method, preset)
                except SflError as error:
                    configs[f"{env} {method} {preset}"] = f"SflError: {error}"
    return json.dumps(configs, indent=1) + "\n"


def test_every_resolved_config_is_the_recorded_one():
    """The configs `sfl train` starts from, byte for byte (values and key order): a change to a published
    setting, a preset or a declaration shows here by name. After a deliberate change, rewrite the record with
    `python tests/test_config.py` and review its diff."""
    text = resolved_configs()
    if text != RECORD.read_text():
        recorded, now = json.loads(RECORD.read_text()), json.loads(text)
        changed = [key for key in {**recorded, **now} if recorded.get(key) != now.get(key)]
        pytest.fail(f"resolved configs differ from {RECORD.name}: {', '.join(changed[:6]) or 'the key order'}"
                    f"{' ...' if len(changed) > 6 else ''}; if deliberate, run python tests/test_config.py")


def test_paper_presets_match_the_published_settings():
    minigrid = configuration.resolve("minigrid", "sfl")
    published = {"num_levels": 25000, "rollout_steps": 2000, "refresh_every": 100, "buffer_size": 1000,
                 "buffer_fraction": 0.5, "max_episodes": 10, "score": "learnability", "sample_order": "uniform"}
    assert {key: minigrid["sfl"][key] for key in published} == published
    assert (minigrid["ppo"]["num_envs"], minigrid["ppo"]["num_steps"], minigrid["ppo"]["updates"]) == (256, 256, 4500)
    assert (minigrid["ppo"]["clip_eps"], minigrid["ppo"]["lr"], minigrid["network"]["lstm_size"]) == (0.04, 2.5e-4, 256)
    jaxnav = configuration.resolve("jaxnav", "sfl")
    assert (jaxnav["sfl"]["num_levels"], jaxnav["sfl"]["rollout_steps"], jaxnav["sfl"]["buffer_size"]) == (5000, 1000, 100)
    assert (jaxnav["ppo"]["num_steps"], jaxnav["ppo"]["updates"], jaxnav["network"]["gru_size"]) == (512, 2250, 512)
    assert configuration.resolve("jaxnav-multi", "dr")["ppo"]["updates"] == 22850
    table = configuration.resolve("jaxnav", "sfl", "paper-table")
    assert (table["sfl"]["rollout_steps"], table["sfl"]["buffer_fraction"], table["ppo"]["lr"]) == (2000, 1.0, 2.4e-4)
    assert "sfl" not in configuration.resolve("minigrid", "dr")


@pytest.mark.parametrize("env", ["minigrid", "jaxnav", "jaxnav-multi"])
@pytest.mark.parametrize("method", ["sfl", "perfect-regret"])
def test_cpu_learnable_level_rollouts_hold_several_episodes(env, method):
    """A level's success rate from a single episode is 0 or 1, and so its learnability 0: the cpu preset's
    SFL rollouts must hold several whole episodes (the laptop artifact found JaxNav's at one)."""
    from sfl_cli import envs

    config = configuration.resolve(env, method, "cpu")
    episode_limit = envs.make(env, **config["env"]["params"]).default_params.max_steps
    assert config["sfl"]["rollout_steps"] >= 4 * episode_limit


def test_overrides_and_toml(tmp_path):
    path = tmp_path / "exp.toml"
    path.write_text("seeds = 3\n[ppo]\nlr = 1e-4\n[sfl]\nscore = 'peak:0.3'\n")
    config = configuration.resolve("minigrid", "sfl", "cpu", path, {"ppo.num_steps": "64", "env.params.n_walls": "10"})
    assert (config["seeds"], config["ppo"]["lr"], config["sfl"]["score"]) == (3, 1e-4, "peak:0.3")
    assert config["ppo"]["num_steps"] == 64 and config["env"]["params"]["n_walls"] == "10"


@pytest.mark.parametrize("overrides,message", [
    ({"ppo.learning_rate": "1"}, "unknown config key 'ppo.learning_rate'; did you mean"),
    ({"sfl.bufer_size": "1"}, "did you mean sfl.buffer_size"),
    ({"ppo.lr": "fast"}, "expected a float"),
    ({"sfl.buffer_fraction": "1.5"}, "buffer_fraction must be in [0, 1]"),
    ({"sfl.score": "regret"}, "unknown score 'regret'"),
    ({"env.params.n_wall": "3"}, "unknown parameter 'n_wall'"),
    ({"sfl.num_levels": "100", "sfl.buffer_size": "10", "sfl.score_batch": "30"}, "multiple of sfl.score_batch"),
])
def test_bad_overrides(overrides, message):
    with pytest.raises(SflError, match=message.replace("[", r"\[").replace("]", r"\]")):
        configuration.resolve("minigrid", "sfl", "paper", None, overrides)


def test_bad_names_and_files(tmp_path):
    for args in [("chess", "sfl"), ("minigrid", "regret"), ("minigrid", "sfl", "gpu")]:
        with pytest.raises(SflError, match="unknown"):
            configuration.resolve(*args)
    (tmp_path / "bad.toml").write_text("[ppo\n")
    with pytest.raises(SflError, match="not valid TOML"):
        configuration.resolve("minigrid", "dr", "paper", tmp_path / "bad.toml")


def test_an_env_gives_only_what_differs_from_the_published_ppo_settings(monkeypatch):
    """`config.PPO` fills what an env's `defaults["ppo"]` leaves out, in its own key order; the length of the
    rollouts and of the run have no published value, so an env that leaves one out is refused by name."""
    from sfl_cli import plugins
    from sfl_cli.envs.minigrid import MinigridMaze

    class Short(MinigridMaze):
        name = "short"
        defaults = {**MinigridMaze.defaults, "ppo": {"updates": 7, "lr": 1e-3}}

    monkeypatch.setitem(plugins.ENVS._classes, "short", Short)
    with pytest.raises(SflError, match="env 'short' declares no 'ppo.num_steps' settings"):
        configuration.preset("short", "dr")
    Short.defaults = {**Short.defaults, "ppo": {"num_steps": 8, "updates": 7, "lr": 1e-3}}
    ppo = configuration.preset("short", "dr")["ppo"]
    assert ppo == {**configuration.PPO, "num_steps": 8, "updates": 7, "lr": 1e-3}
    assert list(ppo) == list(configuration.PPO) and ppo["clip_eps"] == 0.04 and ppo["chunk_steps"] is None


if __name__ == "__main__":  # rewrite the record after a deliberate change to a published setting
    RECORD.write_text(resolved_configs())


def test_flatten_by_hand():
    tree = {"ppo": {"lr": 1, "clip": {"eps": 0.2}}, "env": {"name": "minigrid", "params": {"n_walls": 3}},
            "method": "dr", "trackers": {}}
    assert configuration.flatten(tree) == {"ppo.lr": 1, "ppo.clip.eps": 0.2, "env.name": "minigrid",
                                           "env.params.n_walls": 3, "method": "dr"}
    assert configuration.flatten(tree, keep=("env.params",), keep_empty=True) == {
        "ppo.lr": 1, "ppo.clip.eps": 0.2, "env.name": "minigrid", "env.params": {"n_walls": 3}, "method": "dr",
        "trackers": {}}
    assert configuration.flatten({"ppo.lr": 1, "ppo": {"epochs": 2}}) == {"ppo.lr": 1, "ppo.epochs": 2}
