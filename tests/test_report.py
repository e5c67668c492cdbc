"""`sfl report` end to end on the shared tiny Minigrid runs: its --json object is what `sfl cvar`, `sfl
dominate`, `sfl eval` and `sfl curves` print, cached per-level results are not rolled out again, the page
is self-contained and every number in its tables is one of the JSON's, bad input writes nothing, and (where
Debian's chromium is installed) the page is checked in a real headless browser at 1280 and 390 px."""

import base64
import contextlib
import html.parser
import io
import json
import re
import shutil

import jax
import numpy as np
import pytest
from PIL import Image

from browser_support import Browser, chromium
from sfl_cli import report as reporting
from sfl_cli import runs as run_files
from sfl_cli import statistics, train
from sfl_cli.evaluate import episodes

LEVELS = ("--num-levels", "12", "--episodes", "2")
CI = ("--ci", "95", "--bootstrap-samples", "200")


def cli(*args):
    """The CLI in-process (module-scoped fixtures cannot use capsys) -> (exit code, stdout, stderr)."""
    from sfl_cli.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), pytest.raises(SystemExit) as exit_:
        main([str(arg) for arg in args])
    return exit_.value.code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def copies(tiny_minigrid_runs, tmp_path_factory):
    """The tiny runs copied (their evaluation caches are written here, not into the shared ones)."""
    root = tmp_path_factory.mktemp("report")
    return {name: shutil.copytree(path, root / name) for name, path in tiny_minigrid_runs.items()}


@pytest.fixture(scope="module")
def made(copies):
    page = copies["dr"].parent / "page.html"
    code, out, err = cli("report", copies["dr"], copies["sfl"], *LEVELS, "--bootstrap-samples", "200", "-o", page,
                         "--json")
    assert code == 0, err
    return page, json.loads(out), err


def at(report, path):
    for key in path:
        report = report[key]
    return report


class Spans(html.parser.HTMLParser):
    """The number spans (data-path, data-fmt, text) and every table cell's text outside them."""

    def __init__(self):
        super().__init__()
        self.spans, self.cells, self._span, self._cell = [], [], None, None

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "span" and attrs.get("class") == "n":
            self._span = [attrs["data-path"], attrs["data-fmt"], ""]
        elif tag == "td":
            self._cell = ""

    def handle_endtag(self, tag):
        if tag == "span" and self._span is not None:
            self.spans.append(tuple(self._span))
            self._span = None
        elif tag == "td" and self._cell is not None:
            self.cells.append(self._cell)
            self._cell = None

    def handle_data(self, data):
        if self._span is not None:
            self._span[2] += data
        elif self._cell is not None:
            self._cell += data


def check_numbers(spans, cells, report) -> int:
    """Every number span shows its JSON value as its format writes it; no digit in a cell outside a span."""
    for path, fmt, text in spans:
        value = at(report, json.loads(path))
        assert (str(value) if fmt == "s" else format(value, fmt)) == text, (path, value, text)
    assert not [cell for cell in cells if re.search(r"\d", cell)]
    return len(spans)


def without_warnings(printed: dict, report: dict) -> dict:
    """A command's --json without its `warnings`, each of which the report lists too (in its one list)."""
    warned = printed.pop("warnings", [])
    assert {line.removeprefix("warning: ") for line in warned} <= set(report["warnings"]), warned
    return printed


def test_json_is_what_the_other_commands_print(made, copies):
    _, report, _ = made
    runs = (copies["dr"], copies["sfl"])
    code, out, err = cli("cvar", *runs, *LEVELS, *CI, "--compare", runs[0], "--json")
    assert code == 0, err
    assert report["cvar"] == without_warnings(json.loads(out), report)
    assert "differences" in report["cvar"] and report["cvar"]["runs"][0]["mean_success"]["ci_level"] == 95
    code, out, err = cli("dominate", *runs, *LEVELS, *CI, "--json")
    assert code == 0, err
    assert report["dominate"] == without_warnings(json.loads(out), report)
    code, out, err = cli("eval", *runs, "--episodes", "2", *CI, "--json")
    assert code == 0, err
    assert report["test_set"] == without_warnings(json.loads(out), report)
    assert report["test_set"]["test_set"] == "holdout"
    for x in ("total_env_steps", "wall_seconds"):  # the tiny runs log no test_success (eval.every = 0)
        code, out, err = cli("curves", *runs, "--metric", "mean_return", "--x", x, *CI, "--json")
        assert code == 0, err
        expected = json.loads(out)
        for row, label in zip(expected["runs"], ("dr", "sfl")):
            row["run"] = label
        assert report["curves"][x] == without_warnings(expected, report)
    assert report["buffers"] is None and report["score_analysis"] == []  # trained with probe.every = 0


def test_cached_results_are_not_rolled_out_again(made, copies, monkeypatch):
    rolled = []
    real = episodes.evaluate_levels
    monkeypatch.setattr(episodes, "evaluate_levels", lambda *args, **kw: rolled.append(len(args[5])) or real(*args, **kw))
    bootstrap = statistics.Bootstrap(95, 200)
    again = reporting.build([str(copies["dr"]), str(copies["sfl"])], num_levels=12, episodes=2, bootstrap=bootstrap,
                            test_set="none")
    assert rolled == [] and again["test_set"] is None
    assert again["cvar"] == made[1]["cvar"] and again["dominate"] == made[1]["dominate"]


def test_runs_ledger_config_and_warnings(made, copies):
    _, report, err = made
    assert [row["run"] for row in report["runs"]] == ["dr", "sfl"] and report["baseline"] == "dr"
    for row, name in zip(report["runs"], ("dr", "sfl")):
        status = run_files.read_json(copies[name] / run_files.STATUS)
        assert row["stopped_by"] == "finished" and row["state"] == "finished"
        for key in reporting.LEDGER_KEYS + ("updates_done", "updates_total"):
            assert row[key] == status[key]
    differing = {entry["key"]: entry["values"] for entry in report["config_differences"]}
    assert differing["method"] == ["dr", "sfl"] and differing["seeds"] == [2, 1]
    assert "ppo.lr" not in differing and not any(key.startswith("versions") for key in differing)
    warnings = report["warnings"]
    assert any(line.startswith("one seed: sfl ") for line in warnings)
    # Trained at the cpu preset's 25 walls: evaluated on the shipped 25-wall set, with no distribution warning.
    assert report["levels"].endswith("minigrid-25walls-10k.parquet") and report["level_params"]["n_walls"] == 25
    assert not any("evaluating levels of" in line for line in warnings)
    assert all(f"warning: {line}" in err for line in warnings)
    (headline,) = report["headline"]
    assert headline["run"] == "sfl" and headline["alpha"] == "10"  # the α nearest 10 %
    low, high = headline["mean_success"]["ci"]
    assert headline["verdict"] == ("ahead" if low > 0 else "behind" if high < 0 else "not distinguishable")
    assert headline["mean_success"] == report["cvar"]["differences"][0]["mean_success"]
    assert headline["probability_baseline_better"] == report["dominate"]["comparisons"][0]["probability_of_improvement"]
    made_by = report["provenance"]
    assert made_by["command"].startswith("sfl report ") and made_by["packages"]["sfl"] == made_by["sfl_version"]


def test_page_is_self_contained_and_its_numbers_are_the_json(made):
    page, report, err = made
    text = page.read_text()
    assert f"wrote {page} ({len(text.encode()) / 1024:,.0f} kB, 5 figures)" in err.replace("\n", " ")
    assert len(text.encode()) < 1_000_000 and "<script" not in text and "@import" not in text
    assert not re.search(r"""(src|href)=["'](?!data:|#)""", text)  # images inline, links within the page
    images = re.findall(r'<img src="data:image/png;base64,([^"]+)"', text)
    assert len(images) == 5  # CVaR, domination, test set, and the curves against each of two counters
    for data in images:
        image = Image.open(io.BytesIO(base64.b64decode(data)))
        image.load()
        assert image.format == "PNG" and image.mode == "P" and min(image.size) > 100
    for section in ("warnings", "summary", "runs", "cvar", "dominate", "test-set", "curves", "provenance"):
        assert f'id="{section}"' in text
    assert 'id="buffers"' not in text and 'id="score-analysis"' not in text  # the runs have neither
    parser = Spans()
    parser.feed(text)
    assert check_numbers(parser.spans, parser.cells, report) > 100
    shown = {tuple(json.loads(path)) for path, _, _ in parser.spans}
    for index, run in enumerate(report["cvar"]["runs"]):
        for alpha, stats in run["cvar"].items():
            assert ("cvar", "runs", index, "cvar", alpha, "mean") in shown
            assert ("cvar", "runs", index, "cvar", alpha, "ci", 0) in shown


def fake_jaxnav_run(path):
    """A jaxnav run directory with untrained parameters (no training: only its shapes are traced)."""
    from train_support import tiny

    config = tiny("jaxnav", "dr")
    run_files.create(path, config)
    shapes = jax.eval_shape(train.trainer_for(config)._init_one, jax.random.PRNGKey(0)).train_state.params
    run_files.save_params(path, 0, jax.tree.map(lambda shape: np.zeros(shape.shape, shape.dtype), shapes))
    return path


def test_bad_input_is_one_line_and_writes_nothing(copies, tmp_path):
    page = tmp_path / "page.html"
    (tmp_path / "empty").mkdir()
    cases = {
        "empty": ((copies["dr"], tmp_path / "empty", "-o", page), "config.json is missing"),
        "missing": ((copies["dr"], tmp_path / "nothing", "-o", page), "is not a directory"),
        "envs": ((copies["dr"], fake_jaxnav_run(tmp_path / "nav"), "-o", page), "different envs"),
        "output": ((copies["dr"], "-o", tmp_path / "no" / "page.html"), "does not exist"),
        "directory": ((copies["dr"], "-o", tmp_path), "is a directory"),
        "baseline": ((copies["dr"], "--baseline", copies["sfl"], "-o", page), "--baseline"),
    }
    for name, (args, message) in cases.items():
        code, out, err = cli("report", *args, *LEVELS)
        assert code == 1 and out == "", name
        assert len(err.strip().splitlines()) == 1 and message in err, (name, err)
        assert not page.exists() and not (tmp_path / "no").exists(), name


BROWSER_CHECKS = """(async () => {
  const images = await Promise.all(Array.from(document.images).map(
      image => image.decode().then(() => [image.naturalWidth, image.naturalHeight])));
  const spans = Array.from(document.querySelectorAll('span.n')).map(
      span => [span.dataset.path, span.dataset.fmt, span.textContent]);
  const cells = Array.from(document.querySelectorAll('td')).map(cell => {
      const copy = cell.cloneNode(true); copy.querySelectorAll('span.n').forEach(span => span.remove());
      return copy.textContent; });
  const boxes = Array.from(document.querySelectorAll('.scroll')).map(box => [box.scrollWidth, box.clientWidth]);
  return {images, spans, cells, boxes, resources: performance.getEntriesByType('resource').map(entry => entry.name),
          width: document.documentElement.scrollWidth, viewport: window.innerWidth,
          body: document.body.scrollWidth};
})()"""


@pytest.mark.skipif(chromium() is None, reason="Debian's chromium is not installed (apt-get install -y chromium)")
def test_in_headless_chromium(made, tmp_path):
    page, report, _ = made
    browser = Browser(tmp_path / "profile")
    try:
        for width in (1280, 390):
            browser.open(page.as_uri(), width)
            seen = browser.evaluate(BROWSER_CHECKS)
            assert len(seen["images"]) == 5 and all(w > 0 and h > 0 for w, h in seen["images"])
            assert check_numbers([tuple(span) for span in seen["spans"]], seen["cells"], report) > 100
            assert seen["viewport"] == width and seen["width"] <= width and seen["body"] <= width  # no overflow
            if width == 390:  # wide tables scroll inside their box instead
                assert any(scroll > client for scroll, client in seen["boxes"])
            assert seen["resources"] == []
            browser.screenshot(tmp_path / f"report-{width}.png")
            assert Image.open(tmp_path / f"report-{width}.png").size[0] == width
        assert browser.errors() == []
        requested = browser.requested()
        assert requested and all(url.startswith(("file://", "data:")) for url in requested)
    finally:
        browser.close()


def test_one_run_has_no_comparison_sections(made, copies, tmp_path):
    bootstrap = statistics.Bootstrap(95, 200)
    alone = reporting.build([str(copies["dr"])], num_levels=12, episodes=2, bootstrap=bootstrap, test_set="none")
    point = lambda row: [(stats["mean"], stats["per_seed"]) for stats in (row["mean_success"], *row["cvar"].values())]
    assert point(alone["cvar"]["runs"][0]) == point(made[1]["cvar"]["runs"][0]) and "differences" not in alone["cvar"]
    assert alone["headline"] == [] and alone["dominate"] is None and alone["config_differences"] == []
    written = reporting.write(alone, tmp_path / "alone.html")
    text = (tmp_path / "alone.html").read_text()
    assert written["figures"] == 3 and written["bytes"] == len(text.encode())  # CVaR and the two curves
    assert 'id="cvar"' in text and 'id="summary"' not in text and 'id="dominate"' not in text
    parser = Spans()
    parser.feed(text)
    check_numbers(parser.spans, parser.cells, alone)


def test_config_differences_leave_out_versions_and_history():
    from types import SimpleNamespace

    run = lambda config: SimpleNamespace(trained=SimpleNamespace(config=config), imported=False)
    first = {"ppo": {"lr": 1e-3, "epochs": 1}, "history": [{"from_update": 1}], "versions": {"jax": "1"}, "b": [1, 2]}
    second = {"ppo": {"lr": 3e-4, "epochs": 1}, "history": [], "versions": {"jax": "2"}, "b": [1], "c": "x"}
    assert reporting.config_differences([run(first), run(second)]) == [
        {"key": "ppo.lr", "values": [1e-3, 3e-4]}, {"key": "b", "values": ["[1, 2]", "[1]"]},
        {"key": "c", "values": [None, "x"]}]
