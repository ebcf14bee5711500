"""Atomic writes: a file (or a directory) appears complete or not at all.

Every writer in vigraph goes through these helpers: data is written to a temporary sibling,
flushed and fsynced, then renamed over the target (``os.replace`` is atomic on POSIX), so an
interrupted run never leaves a half-written file and never destroys what was there before.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from .outputs import check_output, remove_stale, write_marker


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def atomic_write(path: str | Path, mode: str = "w", encoding: str | None = "utf-8") -> Iterator:
    """Open a temporary file next to ``path``; on success rename it onto ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp")
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes it private; use the usual mode
        with os.fdopen(fd, mode, encoding=None if "b" in mode else encoding,
                       newline=None if "b" in mode else "\n") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (UTF-8)."""
    with atomic_write(path) as f:
        f.write(text)


def jsonable(x: Any, drop: tuple[str, ...] = ()) -> Any:
    """A JSON-ready copy: numpy scalars as Python numbers, non-finite floats as null, tuples as
    lists, dict keys as strings; keys named in ``drop`` left out (at any depth)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v, drop) for k, v in x.items() if k not in drop}
    if isinstance(x, (list, tuple)):
        return [jsonable(v, drop) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if np.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def write_json_atomic(path: str | Path, obj: Any, drop: tuple[str, ...] = ()) -> None:
    """``obj`` (through :func:`jsonable`) as indented JSON, written atomically."""
    write_text_atomic(path, json.dumps(jsonable(obj, drop), indent=2))


@contextmanager
def atomic_directory(target: str | Path, command: str, overwrite: bool = False,
                     inputs=()) -> Iterator[Path]:
    """Build the folder output of ``vigraph command`` in a temporary sibling and move it to
    ``target`` when complete, marked as that command's (vigraph.io.outputs).

    ``target`` is checked by :func:`vigraph.io.outputs.check_output` (never an input, an
    existing one only with ``overwrite`` and only when it is a previous output of the same
    command) before the work and again before the swap; the old folder is removed only after
    the new one is in place. A run that ends by an exception (Ctrl-C, out of memory) removes its
    temporary folder; one killed outright leaves it, and the next run at ``target`` removes it
    (:func:`remove_stale`).
    """
    target = check_output(target, command, overwrite, inputs)
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_stale(target)
    tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.{os.getpid()}.", suffix=".tmp"))
    try:
        os.chmod(tmp, 0o777 & ~_umask())
        yield tmp
        write_marker(tmp, command)
        check_output(target, command, overwrite)  # nobody put anything there meanwhile
        old = None
        if target.exists():
            old = target.parent / f".{target.name}.old-{os.getpid()}"
            os.replace(target, old)
        os.replace(tmp, target)
        if old is not None:
            shutil.rmtree(old) if old.is_dir() else old.unlink()
    except BaseException:
        from ..process_pool import sigint_ignored
        with sigint_ignored():  # a second Ctrl-C does not leave the half-written folder behind
            shutil.rmtree(tmp, ignore_errors=True)
        raise
