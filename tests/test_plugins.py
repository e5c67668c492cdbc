"""Plug-ins: a toy env and a toy curriculum of a package outside sfl_cli (tests/plugins/sfl_toy_env),
registered through the entry points of its pyproject (written into a *.dist-info on sys.path, as pip
would install them, without installing anything), end to end through the CLI; and the env contract,
checked on every registered env."""

import json
import sys
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfl_cli import config as configuration, curricula, envs, generate, levelsets, plugins, runs, train
from sfl_cli.errors import SflError

TOY = Path(__file__).resolve().parent / "plugins" / "sfl_toy_env"
TINY = {"ppo.num_envs": "4", "ppo.num_steps": "16", "ppo.updates": "3", "ppo.epochs": "1", "ppo.minibatches": "2",
        "network.hidden_size": "8", "network.gru_size": "8", "network.head_size": "8", "sfl.num_levels": "8",
        "sfl.score_batch": "8", "sfl.buffer_size": "2", "sfl.rollout_steps": "32", "sfl.refresh_every": "2",
        "plr.capacity": "8", "eval.every": "0", "probe.every": "0", "run.checkpoint_every": "1"}


def write_distribution(folder: Path, name: str, entry_points: dict[str, dict[str, str]]) -> None:
    """A *.dist-info of distribution `name` declaring `entry_points` ({group: {name: target}}) in `folder`."""
    info = folder / f"{name.replace('-', '_')}-0.1.0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1.0\n")
    (info / "entry_points.txt").write_text("".join(
        f"[{group}]\n" + "".join(f"{key} = {target}\n" for key, target in points.items()) + "\n"
        for group, points in entry_points.items()))


class Installed:
    """Distributions put on sys.path (their *.dist-info, and the folder of their code) and taken off again."""

    def __init__(self, root: Path):
        self.root, self.paths = root, []

    def add(self, name: str, entry_points: dict, code: Path | None = None) -> None:
        folder = self.root / name
        write_distribution(folder, name, entry_points)
        added = [str(folder)] + ([str(code)] if code is not None else [])
        sys.path[:0] = added
        self.paths += added
        plugins.reset()

    def remove(self) -> None:
        for path in self.paths:
            sys.path.remove(path)
        plugins.reset()


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    """The toy package registered by the entry points its pyproject declares."""
    project = tomllib.loads((TOY / "pyproject.toml").read_text())["project"]
    installed = Installed(tmp_path_factory.mktemp("site"))
    installed.add(project["name"], project["entry-points"], code=TOY)
    yield project["entry-points"]
    installed.remove()


@pytest.fixture
def extra(tmp_path):
    installed = Installed(tmp_path)
    yield installed
    installed.remove()


def test_the_toy_plugin_is_listed_with_its_package(toy, run_cli):
    code, out, _ = run_cli("envs", "--json")
    rows = {row["name"]: row for row in json.loads(out)}
    assert code == 0 and list(rows)[:4] == ["minigrid", "jaxnav", "jaxnav-multi", "xland"]
    # No mutator: no ACCEL; every other built-in curriculum and the toy one train on it.
    assert rows["toy-line"] == {"name": "toy-line", "package": "sfl-toy-env", "class": "sfl_toy_env:ToyLine",
                                "curricula": ["dr", "sfl", "plr", "robust-plr", "perfect-regret", "fixed-pool"],
                                "test_sets": [], "default_test_set": None}
    assert rows["xland"]["curricula"] == ["dr", "sfl", "plr"] and rows["minigrid"]["package"] == plugins.BUILT_IN
    code, out, _ = run_cli("methods", "--json")
    methods = {row["name"]: row for row in json.loads(out)}
    assert methods["fixed-pool"] == {"name": "fixed-pool", "package": "sfl-toy-env",
                                     "class": "sfl_toy_env.curriculum:FixedPool", "sections": ["pool"],
                                     "score_key": None, "scores": [],
                                     "envs": ["minigrid", "jaxnav", "jaxnav-multi", "toy-line"]}
    assert methods["accel"]["envs"] == ["minigrid", "jaxnav", "jaxnav-multi"]
    assert methods["plr"]["score_key"] == "plr.score" and "maxmc" in methods["plr"]["scores"]
    code, out, _ = run_cli("envs")
    assert code == 0 and "toy-line" in out and "sfl-toy-env" in out


def test_presets_come_from_the_declarations(toy):
    config = configuration.preset("toy-line", "plr", "paper")
    assert config["ppo"]["num_envs"] == 16 and config["network"] == {"hidden_size": 32, "gru_size": 32, "head_size": 32}
    assert config["plr"]["capacity"] == 64 and config["plr"]["replay_prob"] == 0.5  # its value over PLR's defaults
    assert configuration.preset("toy-line", "dr", "cpu")["ppo"]["updates"] == 20
    # No paper-table entry: the published settings, not a KeyError.
    assert configuration.preset("toy-line", "sfl", "paper-table") == {**configuration.preset("toy-line", "sfl"),
                                                                       "preset": "paper-table"}
    assert configuration.preset("toy-line", "fixed-pool")["pool"] == {"size": 16}
    with pytest.raises(SflError, match="accel needs a level mutator; env 'toy-line' has none"):
        configuration.preset("toy-line", "accel")
    with pytest.raises(SflError, match="pool.size must be at least 1"):
        configuration.resolve("toy-line", "fixed-pool", "paper", None, {"pool.size": "0"})


# Slow tier: three toy trainings and their evaluations compile for about 40 s; the contract and
# registration tests above keep the plug-in path in the default suite.
@pytest.mark.slow
def test_the_toy_env_end_to_end(toy, run_cli, tmp_path):
    """sample-levels; train with dr, sfl and plr (two seeds: vmapped); then cvar and curves, on the toy env."""
    levels = tmp_path / "toy.parquet"
    code, out, err = run_cli("sample-levels", "--env", "toy-line", "-n", 16, "-o", levels, "--solvable-only", "--json")
    assert code == 0, err
    assert json.loads(out)["levels"] == 16
    level_set = levelsets.read(levels)
    assert level_set.env_name == "toy-line" and level_set.column("solvable").all()
    for method in ("dr", "sfl", "plr"):
        sets = [arg for key, value in TINY.items() if not key.startswith(("sfl.", "plr.")) or key.startswith(method)
                for arg in ("--set", f"{key}={value}")]
        code, out, err = run_cli("train", "--env", "toy-line", "--method", method, "--seeds", 2,
                                 "--out", tmp_path / method, "--json", *sets)
        assert code == 0, err
        assert json.loads(out)["state"] == "finished"
        assert [(row["update"], row["seed"]) for row in runs.read_metrics(tmp_path / method)] == [
            (update, seed) for update in range(3) for seed in (0, 1)]
    assert levelsets.read(tmp_path / "plr" / "buffer-seed-1.parquet").env_name == "toy-line"
    code, out, err = run_cli("cvar", tmp_path / "dr", tmp_path / "sfl", "--levels", levels, "--episodes", 2, "--json")
    assert code == 0, err
    report = json.loads(out)
    assert [list(run["cvar"]) for run in report["runs"]] == [["10", "50", "100"]] * 2  # the env's declared α
    code, out, err = run_cli("curves", tmp_path / "dr", tmp_path / "plr", "--metric", "success_rate", "--json")
    assert code == 0, err
    curves = json.loads(out)["runs"]
    assert [len(run["metrics"]["success_rate"]["mean"]) for run in curves] == [3, 3]


def test_a_method_without_scores_refuses_score(toy, run_cli, tmp_path):
    code, _, err = run_cli("train", "--env", "toy-line", "--method", "fixed-pool", "--score", "maxmc", "--dry-run")
    assert code == 1 and "--score does not apply to --method fixed-pool" in err


@pytest.mark.parametrize("entry_points,message", [
    ({"sfl.envs": {"minigrid": "sfl_cli.envs.minigrid:MinigridMaze"}},
     "two packages register the env 'minigrid' (sfl.envs): sfl-cli and sfl-clash; uninstall one of them"),
    ({"sfl.envs": {"broken": "sfl_no_such_module:Env"}},
     "the env 'broken' of sfl-clash (entry point 'sfl_no_such_module:Env' in sfl.envs) cannot be loaded "
     "(ModuleNotFoundError: No module named 'sfl_no_such_module'); reinstall or uninstall sfl-clash"),
    ({"sfl.envs": {"broken": "sfl_cli.curricula.dr:DomainRandomisation"}},
     "is not a subclass of sfl_cli.envs.base.Environment; fix the entry point"),
    ({"sfl.envs": {"broken": "sfl_cli.envs.minigrid:MinigridMaze"}},
     "is a class named 'minigrid', not 'broken'"),
    ({"sfl.curricula": {"sfl": "sfl_cli.curricula.dr:DomainRandomisation"}},
     "two packages register the method 'sfl' (sfl.curricula): sfl-cli and sfl-clash"),
])
def test_a_bad_plugin_is_one_clear_error_line(extra, run_cli, entry_points, message):
    extra.add("sfl-clash", entry_points)
    names = [*entry_points.get("sfl.envs", {}), *entry_points.get("sfl.curricula", {})]
    env, method = ("minigrid", names[0]) if "sfl.curricula" in entry_points else (names[0], "dr")
    for args in (["train", "--env", env, "--method", method, "--dry-run"], ["envs"], ["methods"]):
        code, out, err = run_cli(*args)
        assert code == 1 and out == "" and err.count("\n") == 1 and message in err, (args, err)


def test_registry_lookups_import_nothing_until_asked(extra):
    """A plug-in's module is imported only when its name is used, not when names are listed."""
    extra.add("sfl-lazy", {"sfl.envs": {"lazy": "sfl_lazy_never_imported:Env"}})
    assert "lazy" in envs.names() and "sfl_lazy_never_imported" not in sys.modules
    with pytest.raises(SflError, match="cannot be loaded"):
        envs.make("lazy")


# --- the env contract, on every registered env ---------------------------------------------------
@pytest.mark.parametrize("name", [*plugins.ENVS.built_in, "toy-line"])
def test_the_env_contract(name, request, tmp_path):
    """Sampling under jit and vmap is determined by the key; levels round-trip through Parquet exactly;
    solvable-only sampling gives solvable levels."""
    if name == "toy-line":
        request.getfixturevalue("toy")
    env = envs.make(name)
    params = env.default_params
    sample = jax.jit(jax.vmap(env.sample_level, (0, None)))
    keys = jax.random.split(jax.random.PRNGKey(3), 6)
    levels, other = sample(keys, params), sample(jax.random.split(jax.random.PRNGKey(4), 6), params)
    leaves = lambda tree: [np.asarray(leaf) for leaf in jax.tree.leaves(tree)]
    assert all(np.array_equal(a, b) for a, b in zip(leaves(levels), leaves(sample(keys, params))))
    assert not all(np.array_equal(a, b) for a, b in zip(leaves(levels), leaves(other)))

    levelsets.write(tmp_path / "levels.parquet", name, levels, params=params)
    back = levelsets.read(tmp_path / "levels.parquet", expected_env=name)
    assert back.params == params and len(back) == 6
    assert all(np.array_equal(a, b) for a, b in zip(leaves(levels), leaves(back.levels)))

    solvable, attempts = generate._sampler(env, params, True)(jax.random.PRNGKey(0), jnp.int32(0), 8)
    assert np.all(np.asarray(attempts) >= 1)
    assert np.all(np.asarray(jax.vmap(env.is_solvable, (0, None))(solvable, params)))


@pytest.mark.parametrize("method", [pytest.param("robust-plr", marks=pytest.mark.slow),
                                    pytest.param("perfect-regret", marks=pytest.mark.slow), "fixed-pool"])
def test_every_other_supported_method_updates_the_toy_env(toy, method):
    """One jitted update over two vmapped seeds of each curriculum the toy env supports beyond those trained
    end to end above (the built-in envs: test_train.py trains dr and sfl on each, the slow
    test_method_matrix.py every other method)."""
    assert set(curricula.supported(envs.env_class("toy-line"))) == {"dr", "sfl", "plr", "robust-plr",
                                                                    "perfect-regret", "fixed-pool"}
    section = {"robust-plr": "plr", "perfect-regret": "sfl"}.get(method)
    overrides = {k: v for k, v in TINY.items() if not k.startswith(("sfl.", "plr.")) or k.startswith(f"{section}.")}
    config = configuration.resolve("toy-line", method, "cpu", None, {**overrides, "seeds": "2"})
    trainer = train.trainer_for(config)
    states = trainer.init(train.seed_keys(config))
    if trainer.curriculum.refresh_every:
        states = trainer.refresh(states)
    states, metrics = trainer.update(states)
    assert np.asarray(metrics["mean_return"]).shape == (2,) and np.all(np.isfinite(metrics["mean_return"]))
    if method == "fixed-pool":  # its state is a pool of 16 levels per seed, and each update draws from it
        pool = jax.tree.map(lambda x: np.asarray(x[0]), states.curriculum)
        chosen, _ = trainer.curriculum.levels_for_update(pool, jax.random.PRNGKey(1), 8)
        rows = lambda levels: {(int(s), int(g), tuple(w)) for s, g, w in zip(levels.start, levels.goal, levels.walls)}
        assert len(rows(pool)) > 1 and rows(jax.tree.map(np.asarray, chosen)) <= rows(pool)


def test_the_guide_shows_the_toy_package_as_it_is():
    """docs/extending.md's code blocks are the toy package's files, so the guide's example is the tested one."""
    guide = (Path(__file__).resolve().parents[1] / "docs" / "extending.md").read_text()
    for file in ("pyproject.toml", "sfl_toy_env/__init__.py", "sfl_toy_env/curriculum.py"):
        language = "toml" if file.endswith(".toml") else "python"
        assert f"```{language}\n{(TOY / file).read_text().rstrip()}\n```" in guide, file
