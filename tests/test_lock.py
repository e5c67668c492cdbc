"""requirements/: the locks satisfy pyproject.toml, agree with each other, are what the README's install
(and so CI) uses, and are what this test run is running under (docs/install.md)."""

import importlib.metadata
import re
import tomllib
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from sfl_cli import provenance

ROOT = Path(__file__).resolve().parents[1]
PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)(?:\[([^\]]*)\])?==([^\s;\\]+)")  # name[extras]==version


def locked(name: str) -> dict[str, tuple[str, set[str]]]:
    """{canonical package name: (version, extras on its line)} of requirements/NAME; every entry is pinned
    and hashed."""
    text = (ROOT / "requirements" / name).read_text()
    found = {}
    for block in re.split(r"\n(?=[A-Za-z0-9])", text.split("\n", 2)[2]):  # after uv's two header lines
        match = PIN.match(block)
        assert match and "--hash=sha256:" in block, block[:80]
        extras = {canonicalize_name(extra.strip()) for extra in (match[2] or "").split(",") if extra.strip()}
        found[canonicalize_name(match[1])] = (match[3], extras)
    return found


def pins(name: str) -> dict[str, str]:
    """{canonical package name: version} of requirements/NAME."""
    return {package: version for package, (version, _) in locked(name).items()}


def project() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def test_the_locks_satisfy_pyproject():
    meta = project()
    extras = meta["optional-dependencies"]
    for lock, wanted in (("lock-test.txt", meta["dependencies"] + extras["test"]),
                         ("lock-cuda.txt", meta["dependencies"] + extras["test"] + extras["cuda"])):
        locked = pins(lock)
        for text in wanted:
            requirement = Requirement(text)
            name = canonicalize_name(requirement.name)
            assert name in locked, f"{lock} lacks {name}: run scripts/lock.sh"
            assert requirement.specifier.contains(locked[name], prereleases=True), (lock, text, locked[name])


def test_the_gpu_lock_is_the_cpu_lock_plus_cuda():
    cpu, gpu = pins("lock-test.txt"), pins("lock-cuda.txt")
    assert {name: gpu[name] for name in cpu} == cpu
    extra = set(gpu) - set(cpu)
    assert extra and all(name.startswith(("jax-cuda12", "nvidia-")) for name in extra), extra
    assert gpu["jax-cuda12-plugin"] == gpu["jaxlib"] == cpu["jax"]


def test_the_readme_install_and_ci_use_the_lock():
    command = ("python3 -m venv .venv && . .venv/bin/activate && pip install -r requirements/lock-test.txt && "
               "pip install --no-deps -e .")
    assert command in (ROOT / "README.md").read_text().splitlines()
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert command in ci and "python -m pytest && python -m pytest -m slow" in ci[ci.index(command) + 1]
    assert command in (ROOT / "docs" / "install.md").read_text()


def test_this_environment_is_the_locked_one():
    """The packages the numbers depend on are installed at the lock's versions (CI installs the lock; a
    failure here means another environment: pip install -r requirements/lock-test.txt)."""
    versions = pins("lock-test.txt")
    installed = {name: importlib.metadata.version(name) for name in provenance.RECORDED}
    assert installed == {name: versions[name] for name in provenance.RECORDED}


def test_the_lock_names_every_extra_a_locked_package_needs():
    """pip's --require-hashes mode takes `google-api-core[grpc]` (needed by google-cloud-storage-control)
    for a requirement of its own: unless the pinned line says `google-api-core[grpc]==…`, pip looks up the
    newest release for it and refuses the install as unpinned (CI failed so once google-api-core 2.46.2 was
    out). scripts/lock.sh's --no-strip-extras writes them; checked here for the packages installed."""
    lock = locked("lock-test.txt")
    missing = []
    for dist in importlib.metadata.distributions():
        parent = canonicalize_name(dist.metadata["Name"])
        if parent not in lock:
            continue
        wanted_by_parent = lock[parent][1] | {""}
        for text in dist.requires or []:
            requirement = Requirement(text)
            child = canonicalize_name(requirement.name)
            needed = {canonicalize_name(extra) for extra in requirement.extras}
            applies = requirement.marker is None or any(requirement.marker.evaluate({"extra": extra})
                                                        for extra in wanted_by_parent)
            if needed and applies and child in lock and not needed <= lock[child][1]:
                missing.append(f"{parent} needs {child}[{','.join(sorted(needed))}]")
    assert not missing, f"{missing}: run scripts/lock.sh (it passes --no-strip-extras)"
