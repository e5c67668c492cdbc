"""What a run was made with: the versions of the packages its numbers depend on and the device it trained
on (recorded in the run's config.json by `runs.create`, and in each `--resume`'s history entry), and the
one line that says when the installed versions differ from a run's (docs/install.md).

Results of the same run under other versions of jax, jaxlib, flax, optax or sfl may differ in the last
bits (XLA compiles the same program differently), and timings may differ more; the lock in
requirements/ installs the versions the project's own numbers were measured with."""

from __future__ import annotations

import importlib.metadata
import os
import platform

from sfl_cli import __version__

RECORDED = ("jax", "jaxlib", "flax", "optax", "numpy", "pyarrow")  # besides sfl itself
CHECKED = ("sfl", "jax", "jaxlib", "flax", "optax")  # a difference in these is warned about


def versions() -> dict[str, str]:
    """{package: installed version} of sfl and RECORDED (those installed)."""
    found = {"sfl": __version__}
    for name in RECORDED:
        try:
            found[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            pass
    return found


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo on Linux; elsewhere what `platform` knows)."""
    try:
        with open("/proc/cpuinfo") as info:
            for line in info:
                if line.lower().startswith(("model name", "hardware", "cpu model")):
                    return " ".join(line.partition(":")[2].split())
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def cpu_cores() -> int:
    """The cores this process may run on (a container's or a job's share, not the whole machine's)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def device() -> dict:
    """The devices JAX computes on: {platform (cpu, gpu, tpu), kind (e.g. "NVIDIA H100 80GB HBM3"; "cpu"
    on a CPU), count (over every host), processes (hosts of a --distributed run), cpu (the host's CPU
    model), cores (its cores available to this process)}."""
    import jax

    devices = jax.devices()
    return {"platform": devices[0].platform, "kind": devices[0].device_kind, "count": len(devices),
            "processes": jax.process_count(), "cpu": cpu_model(), "cores": cpu_cores()}


def environment() -> dict:
    """{"versions": versions(), "device": device()}: what a run records of the session that trains it."""
    return {"versions": versions(), "device": device()}


def describe(device: dict) -> str:
    """A device record in a few words: "CPU AMD EPYC 7B13 (2 cores)", "2 × NVIDIA H100 80GB HBM3"."""
    if device.get("platform") == "cpu":
        text = f"CPU {device.get('cpu', 'unknown')} ({device.get('cores', '?')} cores)"
    else:
        text = f"{device.get('count', 1)} × {device.get('kind', device.get('platform', 'unknown device'))}"
    processes = device.get("processes", 1)
    return text + (f" over {processes} hosts" if processes > 1 else "")


def differences(recorded: dict, installed: dict | None = None) -> dict[str, tuple[str, str]]:
    """{package: (recorded version, installed version or "none")} for the CHECKED packages whose
    installed version is not the recorded one; packages the record lacks are not compared."""
    installed = versions() if installed is None else installed
    return {name: (recorded[name], installed.get(name, "none")) for name in CHECKED
            if name in recorded and recorded[name] != installed.get(name, "none")}


def _listed(pairs) -> str:
    return ", ".join(f"{name} {version}" for name, version in pairs)


def mismatch_line(recorded: list[tuple[str, dict]], installed: dict | None = None) -> str | None:
    """One warning line for the runs `recorded` ([(label, the run's recorded versions)]) whose versions
    differ from the installed ones, or None when none does:
    'warning: runs/a was trained with jax 0.10.2 and runs/b with jax 0.10.1, flax 0.12.0 (installed: jax
    0.11.0, flax 0.13.0): its results may differ in the last bits, and timings more'."""
    installed = versions() if installed is None else installed
    found = [(label, differences(versions_of_run or {}, installed)) for label, versions_of_run in recorded]
    found = [(label, differing) for label, differing in found if differing]
    if not found:
        return None
    names = [name for name in CHECKED if any(name in differing for _, differing in found)]
    parts = [f"{label} {'was trained ' if index == 0 else ''}with "
             f"{_listed((name, was) for name, (was, _) in differing.items())}"
             for index, (label, differing) in enumerate(found)]
    now = _listed((name, installed.get(name, "none")) for name in names)
    return (f"warning: {', '.join(parts[:-1]) + ' and ' + parts[-1] if len(parts) > 1 else parts[0]} "
            f"(installed: {now}): results may differ in the last bits, and timings more")
