"""The HTML of `sfl report`: one file, figures embedded as palette PNG (base64), styles inline, no script,
no font and no request beyond the file itself.

Every number in a table is a `<span class="n">` that names where it is in the report object (its
`data-path`, a JSON list of keys) and how it is written (`data-fmt`, a Python format spec, or `s` for
str()), so that a reader of the page and a test can tie each one to `sfl report --json`. The figures are
drawn by the functions that `sfl cvar --plot`, `sfl dominate --plot`, `sfl eval --plot` and
`sfl curves --plot` call, from the same report objects.
"""

from __future__ import annotations

import base64
import html
import io
import json
import tempfile
from pathlib import Path

SIZE_MARK = "@@PAGE_SIZE@@"

STYLE = """
*{box-sizing:border-box}
html{-webkit-text-size-adjust:100%}
body{margin:0;background:#fff;color:#1d232a;font:15px/1.45 system-ui,-apple-system,"Segoe UI",Roboto,"Helvetica Neue",Arial,sans-serif}
main{max-width:1200px;margin:0 auto;padding:18px 20px 40px}
h1{font-size:1.45em;margin:.2em 0 .3em;overflow-wrap:anywhere}
h2{font-size:1.15em;margin:1.8em 0 .5em;padding-bottom:.2em;border-bottom:2px solid #e3e7ee}
h3{font-size:1em;margin:1.2em 0 .4em}
p,li,dd{overflow-wrap:anywhere}
.meta{color:#4b5563;font-size:.9em}
.warnings{background:#fff6e6;border-left:4px solid #e69500;padding:.5em 1em .5em 1.6em;margin:1em 0}
.warnings li{margin:.2em 0}
.ok{background:#eef8ef;border-left:4px solid #3c9a4b;padding:.5em 1em;margin:1em 0}
.scroll{overflow-x:auto;max-width:100%;margin:.4em 0 1em;-webkit-overflow-scrolling:touch}
table{border-collapse:collapse;font-size:13px;font-variant-numeric:tabular-nums}
.cap{color:#4b5563;font-size:12px;margin:.6em 0 .2em}
th,td{padding:4px 9px;border-bottom:1px solid #e3e7ee;text-align:right;white-space:nowrap;vertical-align:top}
thead th{background:#f4f6f9;border-bottom:2px solid #d5dbe4}
tbody th{text-align:left;font-weight:600}
table.text td{text-align:left;white-space:normal;overflow-wrap:anywhere;min-width:12em}
.ahead{color:#1f7a34;font-weight:600}.behind{color:#b42318;font-weight:600}
figure{margin:.6em 0 1em}
figure img{display:block;max-width:100%;height:auto;border:1px solid #eef0f4}
figcaption{color:#4b5563;font-size:12px;margin-top:.3em}
code{font-size:.92em;background:#f4f6f9;padding:0 .25em;border-radius:3px;overflow-wrap:anywhere}
nav{display:flex;flex-wrap:wrap;gap:.2em .9em;font-size:.9em;margin:.4em 0}
nav a{white-space:nowrap}
@media (max-width:640px){main{padding:10px 10px 30px}body{font-size:14px}h1{font-size:1.25em}th,td{padding:3px 6px}}
""".strip()


def esc(text) -> str:
    return html.escape(str(text), quote=True)


class Number:
    """Writes numbers as spans tied to the report object."""

    def __call__(self, value, path, fmt: str = ".3f") -> str:
        if value is None:
            return "—"
        shown = str(value) if fmt == "s" else format(value, fmt)
        return (f'<span class="n" data-path="{esc(json.dumps(list(path)))}" data-fmt="{esc(fmt)}">'
                f"{esc(shown)}</span>")

    def stat(self, stats: dict, path, fmt: str = ".3f") -> str:
        """mean [low, high] with an interval, mean ± se without one (± — for one seed)."""
        if stats is None:
            return "—"
        mean = self(stats.get("mean", stats.get("value")), [*path, "mean" if "mean" in stats else "value"], fmt)
        if stats.get("ci") is not None:
            low, high = stats["ci"]
            return f"{mean} [{self(low, [*path, 'ci', 0], fmt)}, {self(high, [*path, 'ci', 1], fmt)}]"
        if "se" in stats:
            return f"{mean} ± {self(stats['se'], [*path, 'se'], fmt.lstrip('+'))}"
        return mean


N = Number()


def table(head: list[str], rows: list[list[str]], caption: str | None = None, text: bool = False) -> str:
    """A table in a horizontally scrolling box; cells are HTML already; the first cell of a row is its header;
    `text`: its cells are aligned left (text, not figures)."""
    parts = [f'<p class="cap">{caption}</p>' if caption else "",  # outside the box: it wraps on a phone
             '<div class="scroll"><table class="text">' if text else '<div class="scroll"><table>']
    parts.append("<thead><tr>" + "".join(f"<th>{cell}</th>" for cell in head) + "</tr></thead><tbody>")
    for row in rows:
        parts.append("<tr><th>" + row[0] + "</th>" + "".join(f"<td>{cell}</td>" for cell in row[1:]) + "</tr>")
    parts.append("</tbody></table></div>")
    return "".join(parts)


def compress_png(data: bytes) -> tuple[bytes, tuple[int, int]]:
    """A matplotlib PNG as a 256-colour palette PNG (a third of the bytes for line plots and heatmaps)."""
    from PIL import Image

    image = Image.open(io.BytesIO(data))
    background = Image.new("RGB", image.size, "white")
    background.paste(image, mask=image.getchannel("A") if "A" in image.getbands() else None)
    out = io.BytesIO()
    background.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE).save(
        out, format="PNG", optimize=True)
    return out.getvalue(), image.size


def figure(draw, data: dict, alt: str, caption: str = "") -> str:
    """`draw(data, path)` (a plotting function) into an embedded image."""
    with tempfile.TemporaryDirectory() as directory:
        path = Path(directory) / "figure.png"
        draw(data, path)
        png, (width, height) = compress_png(path.read_bytes())
    source = "data:image/png;base64," + base64.b64encode(png).decode()
    note = f"<figcaption>{caption}</figcaption>" if caption else ""
    return (f'<figure><img src="{source}" alt="{esc(alt)}" width="{width * 2 // 3}" height="{height * 2 // 3}" '
            f'loading="eager">{note}</figure>')


def _runs_head(report_runs) -> list[str]:
    return [""] + [esc(run["run"]) for run in report_runs]


def _seeds(seeds, path) -> str:
    return ", ".join(N(seed, [*path, index], "d") for index, seed in enumerate(seeds))


# --- sections ------------------------------------------------------------------------------------

def header(report: dict) -> str:
    return (f"<h1>{esc(report['title'])}</h1>"
            f'<p class="meta">{len(report["runs"])} run(s) of <b>{esc(report["env"])}</b>, evaluated on '
            f'{report["num_levels"]:,} levels of <code>{esc(report["levels"])}</code>, {report["episodes"] or "unrecorded"} episodes '
            f'per level. Intervals: {esc(report["interval"])}. Baseline: <b>{esc(report["baseline"])}</b>. '
            f'Made {esc(report["provenance"]["date"])} by sfl {esc(report["provenance"]["sfl_version"])}; '
            f"this page: {SIZE_MARK}, self-contained.</p>")


def warnings(report: dict) -> str:
    if not report["warnings"]:
        return '<div class="ok">No warnings: every run finished, compute is matched within 10 %, the levels are ' \
               "of the training distribution and every run has more than one seed.</div>"
    items = "".join(f"<li>{esc(line)}</li>" for line in report["warnings"])
    return f'<h2 id="warnings">Warnings: read first</h2><ul class="warnings">{items}</ul>'


def summary(report: dict) -> str:
    rows = report["headline"]
    if not rows:
        return ""
    body = []
    for index, row in enumerate(rows):
        path = ["headline", index]
        improvement = row["probability_baseline_better"]
        verdict = row["verdict"]
        css = {"ahead": "ahead", "behind": "behind"}.get(verdict, "")
        body.append([esc(row["run"]), N.stat(row["mean_success"], [*path, "mean_success"], "+.3f"),
                     N.stat(row["cvar"], [*path, "cvar"], "+.3f"),
                     N.stat(improvement, [*path, "probability_baseline_better"]) if improvement else "—",
                     f'<span class="{css}">{esc(verdict)}</span>'])
    alpha = rows[0]["alpha"]
    return ("<h2 id=\"summary\">Which method is ahead</h2>"
            + table(["run", f"mean success − {esc(report['baseline'])}", f"CVaR α={esc(alpha)}% − baseline",
                     f"P({esc(report['baseline'])} &gt; run)", "verdict"], body,
                    "differences against the baseline on the same resampled levels; verdict: ahead / behind where "
                    "the interval of the mean-success difference excludes 0")
            + f"<p class=\"meta\">Compute: see the ledger below; every run is compared as it stopped "
              f"({esc(', '.join(sorted({run['stopped_by'] for run in report['runs']})))}).</p>")


def runs_section(report: dict) -> str:
    rows = []
    for index, run in enumerate(report["runs"]):
        path = ["runs", index]
        updates = f"{N(run['updates_done'], [*path, 'updates_done'], 'd')} / {N(run['updates_total'], [*path, 'updates_total'], 'd')}"
        rows.append([esc(run["run"]), esc(run["method"]), _seeds(run["seeds"], [*path, "seeds"]), esc(run["state"]),
                     esc(run["stopped_by"]), updates,
                     *[N(run[key], [*path, key], ",d") for key in ("train_env_steps", "scoring_env_steps",
                                                                   "eval_env_steps", "total_env_steps")],
                     N(run["wall_seconds"], [*path, "wall_seconds"], ",.1f"),
                     N(run["compile_seconds"], [*path, "compile_seconds"], ",.1f")])
    text = ('<h2 id="runs">The runs</h2>'
            + table(["run", "method", "seeds", "state", "stopped by", "updates", "train env steps", "scoring env steps",
                     "eval env steps", "total env steps", "wall s", "compile s"], rows,
                    "status.json: the compute ledger of the seed that spent most; wall seconds exclude compilation"))
    differences = report["config_differences"]
    if differences:
        body = []
        for index, entry in enumerate(differences):
            cells = []
            for position, value in enumerate(entry["values"]):
                path = ["config_differences", index, "values", position]
                cells.append(N(value, path, "s"))  # numbers, names and JSON text alike tied to the report
            body.append([f"<code>{esc(entry['key'])}</code>", *cells])
        text += "<h3>Config keys that differ between the runs</h3>" + table(["key"] + _runs_head(report["runs"])[1:],
                                                                             body)
    return text


def cvar_section(report: dict) -> str:
    from sfl_cli.plotting import evaluation

    cvar = report["cvar"]
    head = _runs_head(cvar["runs"])
    rows = [["mean success", *[N.stat(run["mean_success"], ["cvar", "runs", i, "mean_success"])
                               for i, run in enumerate(cvar["runs"])]]]
    for alpha in cvar["runs"][0]["cvar"]:
        rows.append([f"CVaR α={esc(alpha)}%", *[N.stat(run["cvar"][alpha], ["cvar", "runs", i, "cvar", alpha])
                                               for i, run in enumerate(cvar["runs"])]])
    text = ('<h2 id="cvar">CVaR of success</h2>'
            + figure(evaluation.cvar_figure, cvar, "CVaR of success against alpha, and mean success per run",
                     "CVaR(α): mean pass-B success on the worst α % of levels by pass A (paper §6); α = 100 is the "
                     "mean success")
            + table(head, rows, f"{cvar['num_levels']:,} levels, {cvar['episodes'] or 'unrecorded'} episodes per level; "
                                f"{esc(report['interval'])}"))
    if cvar.get("differences"):
        diffs = cvar["differences"]
        rows = [["mean success", *[N.stat(d["mean_success"], ["cvar", "differences", i, "mean_success"], "+.3f")
                                   for i, d in enumerate(diffs)]]]
        for alpha in diffs[0]["cvar"]:
            rows.append([f"CVaR α={esc(alpha)}%", *[N.stat(d["cvar"][alpha], ["cvar", "differences", i, "cvar", alpha],
                                                           "+.3f") for i, d in enumerate(diffs)]])
        text += ("<h3>Each run minus the baseline</h3>"
                 + table([""] + [f"{esc(d['run'])} − {esc(d['reference'])}" for d in diffs], rows,
                         "paired: both runs on the same resampled levels in every bootstrap resample"))
    return text


def dominate_section(report: dict) -> str:
    from sfl_cli.plotting import evaluation

    dominate = report["dominate"]
    if not dominate:
        return ""
    reference = esc(dominate["reference"])
    rows = []
    for index, comparison in enumerate(dominate["comparisons"]):
        path = ["dominate", "comparisons", index]
        rows.append([esc(comparison["run"]), *[N(comparison[key], [*path, key], ".1%") for key in
                                               ("better", "equal", "worse")],
                     N.stat(comparison["probability_of_improvement"], [*path, "probability_of_improvement"])])
    return ('<h2 id="dominate">Domination heatmaps</h2>'
            + figure(evaluation.domination_figure, dominate, "domination heatmaps of the baseline against each run",
                     f"per level, {reference}'s pass-A success (x) against the other run's (y), averaged over seeds")
            + table(["run", f"{reference} better", "equal", "worse", f"P({reference} &gt; run)"], rows,
                    "fractions of levels; P: per level the fraction of seed pairs where the baseline is higher (ties "
                    "one half), averaged over levels"))


def test_set_section(report: dict) -> str:
    from sfl_cli.plotting import evaluation

    tests = report["test_set"]
    if not tests:
        return ""
    rows = []
    for index, name in enumerate(tests["levels"]):
        rows.append([esc(name), *[N.stat(run["levels"][index]["success"], ["test_set", "runs", i, "levels", index,
                                                                            "success"])
                                  for i, run in enumerate(tests["runs"])]])
    rows.append(["mean", *[N.stat(run["mean_success"], ["test_set", "runs", i, "mean_success"])
                           for i, run in enumerate(tests["runs"])]])
    return (f'<h2 id="test-set">Hand-designed test set: {esc(tests["test_set"])}</h2>'
            + figure(evaluation.hand_designed_figure, tests, "success and return per hand-designed level")
            + table(["level"] + _runs_head(tests["runs"])[1:], rows,
                    f"success per level, {tests['episodes']} episodes each; intervals over seeds only"))


def curves_section(report: dict) -> str:
    from sfl_cli.plotting.curves import curves_figure

    if not report["curves"]:
        return ""
    text = '<h2 id="curves">Training curves</h2>'
    for x, curves in report["curves"].items():
        rows = []
        for r, run in enumerate(curves["runs"]):
            for metric, curve in run["metrics"].items():
                path = ["curves", x, "runs", r, "metrics", metric]
                last = len(curve["x"]) - 1
                cells = N(curve["mean"][last], [*path, "mean", last])
                if "ci" in curve:
                    cells += (f" [{N(curve['ci'][0][last], [*path, 'ci', 0, last])}, "
                              f"{N(curve['ci'][1][last], [*path, 'ci', 1, last])}]")
                else:
                    cells += f" ± {N(curve['se'][last], [*path, 'se', last])}"
                x_fmt = ",d" if isinstance(curve["x"][last], int) else ",.1f"
                rows.append([esc(run["run"]), esc(metric), N(curve["x"][last], [*path, "x", last], x_fmt), cells])
        text += (f"<h3>against {esc(curves['x_label'])}</h3>"
                 + figure(curves_figure, curves, f"training curves against {x}")
                 + table(["run", "metric", "x reached", "last value"], rows,
                         "the last logged point of each curve" + (f", trailing moving average over {curves['smooth']} "
                                                                   "points" if curves["smooth"] > 1 else "")))
    return text


def buffers_section(report: dict) -> str:
    from sfl_cli.analysis.score_analysis import QUANTITIES

    buffers = report["buffers"]
    if not buffers:
        return ""
    rows = []
    for quantity in QUANTITIES:
        cells = []
        for index, run in enumerate(buffers["runs"]):
            path = ["buffers", "runs", index, quantity]
            cells.append(f"{N(run[quantity]['mean'], [*path, 'mean'])} ± {N(run[quantity]['std'], [*path, 'std'])}")
        rows.append([esc(quantity.replace("_", " ")), *cells])
    return ('<h2 id="buffers">The levels each curriculum trains on (buffer analysis, paper Table 7)</h2>'
            + table([""] + [f"{esc(run['run'])} ({esc(run['method'])})" for run in buffers["runs"]], rows,
                    "measured by the probe, the same for every method, averaged over the probed updates; mean ± std "
                    "over seeds"))


def score_analysis_section(report: dict) -> str:
    if not report["score_analysis"]:
        return ""
    text = '<h2 id="score-analysis">Score analysis (paper §4.2)</h2>'
    for index, summary in enumerate(report["score_analysis"]):
        rows = []
        for name, stats in summary["scores"].items():
            path = ["score_analysis", index, "scores", name]
            rows.append([esc(name), N(stats["vs_success"]["r"], [*path, "vs_success", "r"]),
                         N(stats["vs_success"]["p"], [*path, "vs_success", "p"], ".2g"),
                         N(stats["vs_return"]["r"], [*path, "vs_return", "r"]),
                         N(stats["vs_return"]["p"], [*path, "vs_return", "p"], ".2g"),
                         N(stats["vs_success"]["n"], [*path, "vs_success", "n"], "d")])
        text += (f"<h3>{esc(Path(summary['run']).name)} ({esc(summary['method'])}), seed {summary['seed']}: "
                 f"{summary['levels']} levels</h3>"
                 + table(["score", "r vs success", "p", "r vs return", "p", "levels"], rows,
                         "Pearson correlation of each level score with the level's success and return"))
    return text


def provenance_section(report: dict) -> str:
    made = report["provenance"]
    rows = [["command", f"<code>{N(made['command'], ['provenance', 'command'], 's')}</code>"],
            ["date", N(made["date"], ["provenance", "date"], "s")],
            ["python", N(made["python"], ["provenance", "python"], "s")]]
    rows += [[esc(name), N(version, ["provenance", "packages", name], "s")] for name, version in made["packages"].items()]
    text = '<h2 id="provenance">How this page was made</h2>' + table(["", "value"], rows, text=True)
    trained = made["runs"]
    names = list(dict.fromkeys(name for run in trained for name in run["versions"]))
    if names:
        body = [[esc(name), *[N(run["versions"].get(name), ["provenance", "runs", i, "versions", name], "s")
                              for i, run in enumerate(trained)]] for name in names]
        text += "<h3>Versions each run was trained with</h3>" + table(["package"] + [esc(run["run"]) for run in trained],
                                                                      body)
    return text


SECTIONS = (warnings, summary, runs_section, cvar_section, dominate_section, test_set_section, curves_section,
            buffers_section, score_analysis_section, provenance_section)


def render(report: dict) -> str:
    body = "".join(section(report) for section in SECTIONS)
    anchors = [(anchor, label) for anchor, label in (("warnings", "warnings"), ("summary", "summary"), ("runs", "runs"),
                                                     ("cvar", "CVaR"), ("dominate", "domination"),
                                                     ("test-set", "test set"), ("curves", "curves"),
                                                     ("buffers", "buffers"), ("score-analysis", "score analysis"),
                                                     ("provenance", "provenance")) if f'id="{anchor}"' in body]
    nav = "<nav>" + "".join(f'<a href="#{anchor}">{label}</a>' for anchor, label in anchors) + "</nav>"
    page = ("<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            "<meta http-equiv=\"Content-Security-Policy\" content=\"default-src 'none'; img-src data:; "
            "style-src 'unsafe-inline'\">"
            f"<title>sfl report: {esc(report['title'])}</title><style>{STYLE}</style></head><body><main>"
            + header(report) + nav + body + "</main></body></html>\n")
    size = len(page.encode())
    return page.replace(SIZE_MARK, f"{size / 1024:,.0f} kB")
