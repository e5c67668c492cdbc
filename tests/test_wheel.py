"""The package is self-sufficient: pyproject.toml lists every package, and a wheel built from the tree,
installed in a fresh virtual environment outside the checkout, runs `sfl eval` and `sfl cvar` on the
level sets it ships, with the same answers as the checkout."""

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import tomllib
from pathlib import Path

from sfl_cli.evaluate import inputs

ROOT = Path(__file__).resolve().parents[1]
BUILT_IN = ("minigrid", "jaxnav", "jaxnav-multi", "xland")


def test_pyproject_lists_every_package():
    listed = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    found = {".".join(init.parent.relative_to(ROOT).parts) for init in (ROOT / "sfl_cli").rglob("__init__.py")}
    assert sorted(listed) == sorted(found | {"sfl_cli.shipped"})


def run(*args, **kwargs) -> str:
    done = subprocess.run([str(a) for a in args], capture_output=True, text=True, **kwargs)
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


def install_wheel(tmp_path) -> Path:
    """Build the wheel from a copy of the tree (the build writes build/ and *.egg-info into its source),
    install it alone into a fresh venv, then let that venv see this environment's dependencies: a .pth
    file naming this site-packages directory, whose own .pth files (the checkout's editable sfl among them)
    are not processed. -> the venv's bin directory."""
    source = tmp_path / "source"
    source.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, source / name)
    for name in ("sfl_cli", "levelsets"):
        shutil.copytree(ROOT / name, source / name, ignore=shutil.ignore_patterns("__pycache__"))
    run(sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", tmp_path / "dist", source)
    (wheel,) = (tmp_path / "dist").glob("sfl_cli-*.whl")
    venv = tmp_path / "venv"
    run(sys.executable, "-m", "venv", "--without-pip", venv)
    python = venv / "bin" / "python"
    run(sys.executable, "-m", "pip", "--python", python, "install", "--no-deps", "--no-index", "--quiet", wheel)
    site = Path(run(python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])").strip())
    (site / "dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return venv / "bin"


def test_installed_wheel_evaluates_on_its_shipped_sets(tmp_path, tiny_minigrid_runs, run_cli):
    bin_dir = install_wheel(tmp_path)
    run_dir = shutil.copytree(tiny_minigrid_runs["dr"], tmp_path / "run")
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    env = {key: value for key, value in os.environ.items() if key != "PYTHONPATH"}
    installed = json.loads(run(bin_dir / "python", "-c", "import json, sfl_cli; from sfl_cli import levelsets; "
                               "print(json.dumps([sfl_cli.__file__, str(levelsets.shipped_path('x'))]))",
                               cwd=outside, env=env))
    venv = str(tmp_path / "venv")
    assert all(path.startswith(venv) for path in installed), installed

    test_set = json.loads(run(bin_dir / "sfl", "eval", run_dir, "--json", cwd=outside, env=env))
    holdout = [line.split(":", 1)[1].strip() for line in (ROOT / "levelsets" / "sources" / "minigrid_holdout.txt")
               .read_text().splitlines() if line.startswith("name:")]
    assert test_set["test_set"] == "holdout" and test_set["levels"] == holdout
    code, out, _ = run_cli("eval", run_dir, "--json")
    assert code == 0 and test_set == json.loads(out)

    # Every evaluation set an env declares is in the wheel.
    shipped = {path.name for path in Path(installed[1]).parent.glob("*.parquet")}
    assert shipped == {path.name for path in (ROOT / "levelsets").glob("*.parquet")}
    assert {path.name for name in BUILT_IN for path in inputs.declared_levels(name)} <= shipped
    # The tiny run trained at the cpu preset's 25 walls: the 25-wall set.
    robustness = json.loads(run(bin_dir / "sfl", "cvar", run_dir, "--num-levels", 10, "--json", cwd=outside, env=env))
    assert robustness["levels"] == str(Path(installed[1]).parent / "minigrid-25walls-10k.parquet")
    assert robustness["num_levels"] == 10
    code, out, _ = run_cli("cvar", run_dir, "--num-levels", 10, "--json")
    in_checkout = json.loads(out)
    assert code == 0 and in_checkout["levels"] == str(ROOT / "levelsets" / "minigrid-25walls-10k.parquet")
    assert robustness["runs"] == in_checkout["runs"]
