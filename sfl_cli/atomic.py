"""Atomic writes: every output file appears whole or not at all (a temporary file, then a rename)."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Iterator

from sfl_cli.errors import SflError


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, force: bool = True) -> Iterator[Path]:
    """Yields a temporary path beside `path`; renamed onto `path` only if the block succeeds."""
    path = check_writable(path, force)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        yield temporary
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)


def check_writable(path, force: bool = True) -> Path:
    """SflError unless `path` can be written (and, without `force`, does not exist yet)."""
    path = Path(path)
    if path.exists() and not force:
        raise SflError(f"{path} already exists; pass --force to overwrite it")
    if path.is_dir():
        raise SflError(f"{path} is a directory; give a file name")
    if not path.parent.is_dir():
        raise SflError(f"cannot write {path}: directory {path.parent} does not exist")
    if not os.access(path.parent, os.W_OK):
        raise SflError(f"cannot write {path}: directory {path.parent} is not writable")
    return path


def write_bytes(path, data: bytes, durable: bool = False) -> None:
    """Write `data` to `path` atomically, creating its directory. `durable`: the data reach the disk before
    the rename, and the rename before returning (fsync), so that even a machine's crash leaves the old file
    or the new one whole (a killed process needs no fsync: the page cache outlives it)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as temporary:
        with open(temporary, "wb") as file:
            file.write(data)
            if durable:
                file.flush()
                os.fsync(file.fileno())
    if durable:
        directory = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(directory)
        except OSError:  # some filesystems cannot sync a directory; the rename is still atomic
            pass
        finally:
            os.close(directory)
