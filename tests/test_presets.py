"""`--preset paper-table` against the paper's "Learning Hyperparameters" table (Appendix, Table
`table:ppo-hyperparams`), cell by cell for every env and method it covers; and each place where `paper`
(the published code: paper §4.1–4.3; paper §2.2 and JaxUED; paper Appendix C) differs from it, one by one."""

import pytest

from sfl_cli import config as configuration, curricula, envs
from sfl_cli.errors import SflError

ALL_METHODS = tuple(curricula.names())


def configured_by(section: str) -> tuple:
    """The methods whose config has `section` (their curriculum's declaration `sections`)."""
    return tuple(method for method in ALL_METHODS if section in curricula.curriculum_class(method).sections)


PLR_METHODS, ACCEL_METHODS = configured_by("plr"), configured_by("accel")
XLAND_METHODS = envs.env_class("xland").curricula

COLUMNS = ("jaxnav", "jaxnav-multi", "minigrid", "xland")  # JaxNav single-agent, multi-agent, Minigrid, XLand
_ = None  # a blank cell: the table leaves out a value repeated from the cell to its left
NA = "-"  # the table's "-": the parameter does not apply there

# Transcribed row by row from paper.tex: (section, parameter, cells in COLUMNS order).
TABLE = [
    ("PPO", "Number of Updates", (2250, 22850, 4500, NA)),
    ("PPO", "Number of Meta-Steps", (NA, NA, NA, 298)),
    ("PPO", "# of PPO Updates per Meta-Step", (NA, NA, NA, 128)),
    ("PPO", "gamma", (0.99, _, _, _)),
    ("PPO", "lambda_GAE", (0.95, _, _, _)),
    ("PPO", "PPO number of steps", (512, _, 256, 32)),
    ("PPO", "PPO epochs", (4, _, _, 1)),
    ("PPO", "PPO minibatches per epoch", (4, _, _, 16)),
    ("PPO", "PPO clip range", (0.04, _, _, 0.2)),
    ("PPO", "PPO # parallel environments", (256, _, _, 8192)),
    ("PPO", "Adam learning rate", (2.4e-4, _, _, 1e-3)),
    ("PPO", "Anneal LR", ("yes", _, _, _)),
    ("PPO", "Adam epsilon", (1e-5, _, _, 1e-8)),
    ("PPO", "PPO max gradient norm", (0.5, _, _, _)),
    ("PPO", "PPO value clipping", ("yes", _, _, _)),
    ("PPO", "return normalisation", ("no", _, _, _)),
    ("PPO", "value loss coefficient", (0.5, _, _, _)),
    ("PPO", "entropy coefficient", (0.0, _, _, 0.01)),
    ("PPO", "Fully-connected dimension size", (512, _, _, (16, 256))),
    ("PPO", "Hidden dimension size", (512, _, _, 1024)),
    ("PLR", "Replay rate p", (0.5, _, _, 0.95)),
    ("PLR", "Buffer size K", (1000, _, 8000, 40000)),
    ("PLR", "Scoring function", ("MaxMC", _, _, _)),
    ("PLR", "Prioritisation", ("Top K", _, "Rank", "Rank")),
    ("PLR", "Temperature beta", (NA, _, 1.0, 1.0)),
    ("PLR", "k", (32, _, NA, NA)),
    ("PLR", "staleness coefficient", (0.3, _, _, _)),
    ("PLR", "Duplicate check", ("no", _, _, _)),
    ("ACCEL", "Number of Edits", (5, _, 20, NA)),
    ("ACCEL", "Buffer size K", (8000, _, _, NA)),
    ("ACCEL", "Prioritisation", ("Rank", _, _, NA)),
    ("ACCEL", "Temperature beta", (1.0, _, _, NA)),
    ("SFL", "Batch Size N", (5000, _, 25000, 40000)),
    ("SFL", "Rollout Length L", (2000, _, _, 5070)),
    ("SFL", "Update Period T", (50, 50, 100, 4)),
    ("SFL", "Buffer Size K", (100, 100, 1000, 8192)),
    ("SFL", "Sample Ratio rho", (1.0, 1.0, 0.5, 1.0)),
]
# Cells that are not settings of ours, and why (each is tested where it is).
NOT_SETTINGS = {
    ("PPO", "PPO value clipping"): "ppo.loss_fn always clips the value by ppo.clip_eps "
                                   "(tests/test_agents.py::test_clipped_losses_hand_worked)",
    ("PPO", "return normalisation"): "ppo.loss_fn never normalises returns (only advantages, per minibatch)",
}
# The network rows describe JaxNav's and XLand's networks; Minigrid's (blank there) is JaxUED's, paper Appendix C
# (conv 16, direction Dense 5, LSTM 256, heads 32), in every preset: test_minigrid_network_is_jaxueds.
NOT_COVERED = {("PPO", "Fully-connected dimension size", "minigrid"), ("PPO", "Hidden dimension size", "minigrid")}

PPO_ALL = ALL_METHODS
PLR_ONLY = ("plr", "robust-plr")  # the ACCEL section overrides these rows for ACCEL
METHODS = {"PPO": PPO_ALL, "PLR": PLR_METHODS, "ACCEL": ACCEL_METHODS, "SFL": ("sfl",)}
ROW_METHODS = {("PLR", row): PLR_ONLY for row in ("Buffer size K", "Prioritisation", "Temperature beta", "k")}


def meta(config):
    return config["ppo"]["chunk_steps"] is not None


def yes_no(flag):
    return "yes" if flag else "no"


def network_dense(config):
    net = config["network"]
    if "embed_size" in net:  # XLand: the embeddings, then the heads
        return (net["embed_size"], net["head_size"])
    assert net["hidden_size"] == net["head_size"]  # JaxNav: one width for the encoder and the heads
    return net["hidden_size"]


def rank_temperature(config):
    return config["plr"]["temperature"] if config["plr"]["prioritization"] == "rank" else NA


def topk_k(config):
    return config["plr"]["topk_k"] if config["plr"]["prioritization"] == "topk" else NA


PRIORITISATION = {"topk": "Top K", "rank": "Rank"}
READ = {
    ("PPO", "Number of Updates"): lambda c: NA if meta(c) else c["ppo"]["updates"],
    ("PPO", "Number of Meta-Steps"): lambda c: c["ppo"]["updates"] if meta(c) else NA,
    ("PPO", "# of PPO Updates per Meta-Step"): lambda c: c["ppo"]["num_steps"] // c["ppo"]["chunk_steps"] if meta(c) else NA,
    ("PPO", "gamma"): lambda c: c["ppo"]["gamma"],
    ("PPO", "lambda_GAE"): lambda c: c["ppo"]["gae_lambda"],
    ("PPO", "PPO number of steps"): lambda c: c["ppo"]["chunk_steps"] if meta(c) else c["ppo"]["num_steps"],
    ("PPO", "PPO epochs"): lambda c: c["ppo"]["epochs"],
    ("PPO", "PPO minibatches per epoch"): lambda c: c["ppo"]["minibatches"],
    ("PPO", "PPO clip range"): lambda c: c["ppo"]["clip_eps"],
    ("PPO", "PPO # parallel environments"): lambda c: c["ppo"]["num_envs"],
    ("PPO", "Adam learning rate"): lambda c: c["ppo"]["lr"],
    ("PPO", "Anneal LR"): lambda c: yes_no(c["ppo"]["anneal_lr"]),
    ("PPO", "Adam epsilon"): lambda c: c["ppo"]["adam_eps"],
    ("PPO", "PPO max gradient norm"): lambda c: c["ppo"]["max_grad_norm"],
    ("PPO", "value loss coefficient"): lambda c: c["ppo"]["vf_coef"],
    ("PPO", "entropy coefficient"): lambda c: c["ppo"]["ent_coef"],
    ("PPO", "Fully-connected dimension size"): network_dense,
    ("PPO", "Hidden dimension size"): lambda c: c["network"]["gru_size"],
    ("PLR", "Replay rate p"): lambda c: c["plr"]["replay_prob"],
    ("PLR", "Buffer size K"): lambda c: c["plr"]["capacity"],
    ("PLR", "Scoring function"): lambda c: {"maxmc": "MaxMC"}.get(c["plr"]["score"], c["plr"]["score"]),
    ("PLR", "Prioritisation"): lambda c: PRIORITISATION[c["plr"]["prioritization"]],
    ("PLR", "Temperature beta"): rank_temperature,
    ("PLR", "k"): topk_k,
    ("PLR", "staleness coefficient"): lambda c: c["plr"]["staleness_coeff"],
    ("PLR", "Duplicate check"): lambda c: yes_no(c["plr"]["duplicate_check"]),
    ("ACCEL", "Number of Edits"): lambda c: c["accel"]["num_edits"],
    ("ACCEL", "Buffer size K"): lambda c: c["plr"]["capacity"],
    ("ACCEL", "Prioritisation"): lambda c: PRIORITISATION[c["plr"]["prioritization"]],
    ("ACCEL", "Temperature beta"): rank_temperature,
    ("SFL", "Batch Size N"): lambda c: c["sfl"]["num_levels"],
    ("SFL", "Rollout Length L"): lambda c: c["sfl"]["rollout_steps"],
    ("SFL", "Update Period T"): lambda c: c["sfl"]["refresh_every"],
    ("SFL", "Buffer Size K"): lambda c: c["sfl"]["buffer_size"],
    ("SFL", "Sample Ratio rho"): lambda c: c["sfl"]["buffer_fraction"],
}


def filled(cells):
    """The row with each blank cell given the value to its left."""
    out = []
    for cell in cells:
        out.append(out[-1] if cell is _ else cell)
    return out


PAIRS = [(env, method) for env in COLUMNS for method in ALL_METHODS
         if env != "xland" or method in XLAND_METHODS]


def table_cells(env: str, method: str) -> dict:
    """{(section, parameter): the table's value} of every cell that covers `method` on `env`."""
    column = COLUMNS.index(env)
    return {(section, parameter): filled(row)[column] for section, parameter, row in TABLE
            if (section, parameter) not in NOT_SETTINGS and (section, parameter, env) not in NOT_COVERED
            and method in ROW_METHODS.get((section, parameter), METHODS[section])}


def cells_that_differ(config: dict, env: str, method: str) -> dict:
    """{(section, parameter): (the preset's value, the table's)} where they differ."""
    read = {cell: READ[cell](config) for cell in table_cells(env, method)}
    return {cell: (read[cell], value) for cell, value in table_cells(env, method).items() if read[cell] != value}


def test_the_transcription_is_whole():
    """Every row is read from a preset or said not to be a setting, and starts with a value; every env and
    method is covered; XLand has no ACCEL (its "-" column)."""
    rows = [(section, parameter) for section, parameter, _cells in TABLE]
    assert len(set(rows)) == len(rows) == 37
    assert set(rows) == set(READ) | set(NOT_SETTINGS) and not set(READ) & set(NOT_SETTINGS)
    assert all(row[0] is not _ for _s, _p, row in TABLE)
    assert len(PAIRS) == 3 * 7 + 3 and all(len(table_cells(env, method)) >= 16 for env, method in PAIRS)
    for method in ACCEL_METHODS:
        with pytest.raises(SflError, match="not available for xland"):
            configuration.preset("xland", method, "paper-table")


@pytest.mark.parametrize("env,method", PAIRS)
def test_paper_table_preset_holds_the_table(env, method):
    assert cells_that_differ(configuration.preset(env, method, "paper-table"), env, method) == {}


# Each cell where the published code (`--preset paper`, paper §4.1–4.3; paper §2.2 and JaxUED; paper Appendix C) differs from the table:
# (section, parameter, env) -> (the methods, the published value, why).
JAXNAV_DIFFERENCES = {
    ("PPO", "Adam learning rate"): (PPO_ALL, 2.5e-4, "the published code: 2.5e-4 (table says 2.4e-4)"),
    ("PLR", "Buffer size K"): (PLR_ONLY, 4000, "the published code: published PLR buffer 4000 for both envs"),
    ("PLR", "k"): (PLR_ONLY, 1, "the published code: published top-k with k = 1"),
    ("ACCEL", "Number of Edits"): (ACCEL_METHODS, 20, "the published code: JaxNav 5 (paper) / 20 (published)"),
    ("ACCEL", "Buffer size K"): (ACCEL_METHODS, 4000, "the published code: ACCEL shares PLR's published buffer"),
    ("ACCEL", "Prioritisation"): (ACCEL_METHODS, "Top K", "the published code: published top-k"),
    ("ACCEL", "Temperature beta"): (ACCEL_METHODS, NA, "top-k has no temperature"),
    ("SFL", "Rollout Length L"): (("sfl",), 1000, "the published code: L 1000 (paper table: 2000)"),
    ("SFL", "Sample Ratio rho"): (("sfl",), 0.5, "the published code: ρ 0.5 (paper table: 1.0)"),
}
PUBLISHED_DIFFERENCES = {
    **{(section, parameter, env): difference for env in ("jaxnav", "jaxnav-multi")
       for (section, parameter), difference in JAXNAV_DIFFERENCES.items()},
    ("PPO", "Adam learning rate", "minigrid"): (PPO_ALL, 2.5e-4, "the published code: Minigrid lr 2.5e-4"),
    ("PLR", "Buffer size K", "minigrid"): (PLR_ONLY, 4000, "the published code: published PLR buffer 4000"),
    ("PLR", "Prioritisation", "minigrid"): (PLR_ONLY, "Top K", "the published code: published top-k"),
    ("PLR", "Temperature beta", "minigrid"): (PLR_ONLY, NA, "top-k has no temperature"),
    ("PLR", "k", "minigrid"): (PLR_ONLY, 1, "the published code: published top-k with k = 1 (the table: rank, no k)"),
    ("ACCEL", "Buffer size K", "minigrid"): (ACCEL_METHODS, 4000, "the published code: published buffer 4000"),
    ("ACCEL", "Prioritisation", "minigrid"): (ACCEL_METHODS, "Top K", "the published code: published top-k"),
    ("ACCEL", "Temperature beta", "minigrid"): (ACCEL_METHODS, NA, "top-k has no temperature"),
    ("SFL", "Update Period T", "xland"): (("sfl",), 1, "the published code: XLand's published T is 1 (paper table: 4)"),
}


@pytest.mark.parametrize("env,method", PAIRS)
def test_paper_preset_differs_from_the_table_only_where_documented(env, method):
    table = table_cells(env, method)
    documented = {(section, parameter): (published, table[section, parameter])
                  for (section, parameter, where), (methods, published, _why) in PUBLISHED_DIFFERENCES.items()
                  if where == env and method in methods}
    assert cells_that_differ(configuration.preset(env, method, "paper"), env, method) == documented


def test_minigrid_network_is_jaxueds():
    """The table's network rows (Dense 512, hidden 512) are JaxNav's; Minigrid's network is JaxUED's (paper Appendix C)."""
    for preset in ("paper", "paper-table"):
        for method in PPO_ALL:
            network = configuration.preset("minigrid", method, preset)["network"]
            assert network == {"conv_features": 16, "dir_features": 5, "lstm_size": 256, "head_size": 32}


def test_jaxnav_accel_buffer_is_not_plrs():
    """The issue that found it: paper-table gave JaxNav ACCEL PLR's buffer (1000 levels, top-k 32)."""
    for env in ("jaxnav", "jaxnav-multi"):
        for method in ACCEL_METHODS:
            config = configuration.preset(env, method, "paper-table")
            assert (config["plr"]["capacity"], config["plr"]["prioritization"], config["plr"]["temperature"],
                    config["accel"]["num_edits"]) == (8000, "rank", 1.0, 5)
        plr = configuration.preset(env, "plr", "paper-table")["plr"]
        assert (plr["capacity"], plr["prioritization"], plr["topk_k"]) == (1000, "topk", 32)


# --- the laptop preset: the published proportions at 1/8 of the published envs (docs/train.md#laptop) ----------
def dry_run(env, method, preset):
    """What `sfl train --dry-run --json` prints of the run's plan (its config and `plan.cost_per_update`),
    without the device-memory estimate, which compiles."""
    from sfl_cli import plan

    config = configuration.resolve(env, method, preset, None, {})
    return {"config": config, "cost_per_update": plan.cost_per_update(config)}


@pytest.mark.parametrize("env, max_steps", [("minigrid", 250), ("jaxnav", 500)])
def test_the_laptop_preset_keeps_the_published_proportions(env, max_steps):
    paper, laptop = dry_run(env, "sfl", "paper"), dry_run(env, "sfl", "laptop")
    ratio = lambda plan: plan["cost_per_update"]["scoring_env_steps"] / plan["cost_per_update"]["train_env_steps"]
    assert ratio(laptop) == pytest.approx(ratio(paper), rel=1e-9)  # JaxNav 0.76, Minigrid 7.6
    assert ratio(paper) == pytest.approx({"jaxnav": 5000 * 1000 / 50 / (256 * 512),
                                          "minigrid": 25000 * 2000 / 100 / (256 * 256)}[env])
    p, c = paper["config"], laptop["config"]
    assert c["env"]["params"] == {}  # the paper's level distribution (Minigrid 60 walls, JaxNav fill 0.6)
    assert c["ppo"]["num_envs"] * 8 == p["ppo"]["num_envs"] and c["ppo"]["num_steps"] == p["ppo"]["num_steps"]
    for key in ("rollout_steps", "refresh_every", "buffer_fraction", "max_episodes", "score"):
        assert c["sfl"][key] == p["sfl"][key], key
    assert c["sfl"]["num_levels"] * 8 == p["sfl"]["num_levels"]
    # the buffer's share of the scored levels and of the training envs, within the rounding of 1/8
    assert c["sfl"]["buffer_size"] / c["sfl"]["num_levels"] == pytest.approx(
        p["sfl"]["buffer_size"] / p["sfl"]["num_levels"], rel=0.05)
    # the probe and the test-set evaluation: as published relative to the training steps (1/8 of the levels)
    assert (c["probe"]["levels"] * 8, c["probe"]["every"]) == (p["probe"]["levels"], p["probe"]["every"])
    assert c["eval"] == p["eval"]
    for method in ("plr", "accel"):  # PLR and ACCEL score every level: their rollouts cover an episode limit
        config = dry_run(env, method, "laptop")["config"]
        assert config["ppo"]["num_steps"] >= max_steps
        assert config["plr"]["capacity"] * 8 == dry_run(env, method, "paper")["config"]["plr"]["capacity"]


def _numbers(cell: str) -> list[float]:
    import re

    return [float(number.replace(",", "")) for number in re.findall(r"\d[\d,]*(?:\.\d+)?(?:e-?\d+)?", cell)]


def test_the_laptop_table_in_the_docs_is_the_presets():
    """docs/train.md#laptop, cell by cell: each row's published and laptop values are what `--preset paper` and
    `--preset laptop` resolve for the backticked keys (SFL's, PLR's for plr.*), and its ratio column is
    laptop / published (1/8 within the rounding of a level count)."""
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "train.md").read_text()
    table = text[text.index("| setting | Minigrid: published |"):].split("\n\n")[0].splitlines()[2:]
    assert len(table) >= 12
    checked = 0
    for line in table:
        label, minigrid_paper, minigrid_laptop, jaxnav_paper, jaxnav_laptop, ratio = \
            [cell.strip().strip("*") for cell in line.strip("|").split("|")]
        for env, published, ours in (("minigrid", minigrid_paper, minigrid_laptop), ("jaxnav", jaxnav_paper, jaxnav_laptop)):
            if "scoring env steps per training env step" in label:
                for preset, cell in (("paper", published), ("laptop", ours)):
                    cost = dry_run(env, "sfl", preset)["cost_per_update"]
                    assert f"{cost['scoring_env_steps'] / cost['train_env_steps']:.2g}" == cell, (env, preset)
                checked += 1
                continue
            keys = re.findall(r"`([\w.]+)`", label)
            if not keys:
                assert label == "network" and ratio == "—"
                continue
            method = "plr" if keys[0].startswith("plr.") else "sfl"
            if keys == ["env.params"]:  # both presets: the env's own (published) level distribution
                assert dry_run(env, method, "paper")["config"]["env"]["params"] == {} == \
                    dry_run(env, method, "laptop")["config"]["env"]["params"]
                continue
            values = {}
            for preset, cell in (("paper", published), ("laptop", ours)):
                config = dry_run(env, method, preset)["config"]
                values[preset] = [configuration.flatten(config)[key] for key in keys]
                assert _numbers(cell)[:len(keys)] == pytest.approx(values[preset]), (label, env, preset)
            if ratio != "—":
                first = values["laptop"][0] / values["paper"][0]
                assert first == pytest.approx({"1": 1.0, "1/8": 1 / 8}[ratio], rel=0.05), (label, env)
            checked += 1
    assert checked >= 2 * 10
