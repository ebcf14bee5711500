"""What a command may write over: nothing a user had is ever lost.

The rule every ``--out`` (and ``--viz``, ``--plot``) goes through, checked before any work and
again when the new output replaces the old one:

1. An output never is, nor contains, an input of the command (the dataset, a run being
   evaluated, a calibration or config file): refused whatever the flags.
2. A target that does not exist, or an empty folder, is written.
3. Anything else is replaced only with ``--overwrite``, and only when it is a previous output
   of the same command, unchanged since:

   - a folder output holds a marker, :data:`MARKER`, naming the command and every file it
     wrote; a folder without one, of another command, or holding a file the marker does not
     list (a user's notes, a dataset) is refused;
   - a file output (init.csv, tracks.csv, a bag, an .rrd) is recorded when written in the
     user's output register (:func:`register_path`: ``$VIGRAPH_STATE_DIR``, else
     ``$XDG_STATE_HOME/vigraph``, else ``~/.local/state/vigraph``) with its size and
     modification time; a file not recorded there, or changed since, is refused.

A refusal is one :class:`~vigraph.errors.VigraphError` line saying why (the CLI exits 2).
"""

from __future__ import annotations

import contextlib
import glob
import json
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Iterable, Iterator

from ..errors import VigraphError

# The marker file of a folder output: {"command": ..., "vigraph": version, "files": [...]}.
MARKER = ".vigraph-output.json"
_REGISTER = "outputs.json"


def _resolved(p: str | Path) -> Path:
    return Path(os.path.abspath(Path(p).expanduser())).resolve()


def _is_within(inner: Path, outer: Path) -> bool:
    return inner == outer or outer in inner.parents


def refuse_inputs(target: str | Path, inputs: Iterable[str | Path | None], flag: str = "--out") -> None:
    """Rule 1: a VigraphError when ``target`` is one of ``inputs`` or a folder holding one (paths
    compared after resolving symbolic links; None entries are skipped)."""
    t = _resolved(target)
    for item in inputs:
        if item is None:
            continue
        p = _resolved(item)
        if p == t:
            raise VigraphError(f"{flag} {target} is an input of this command ({item}): refusing to write over it")
        if _is_within(p, t):
            raise VigraphError(f"{flag} {target} contains an input of this command ({item}): refusing to "
                               f"write over it; choose another {flag}")


def _tree(folder: Path) -> list[str]:
    """Every file (and symbolic link, and empty folder) under ``folder``, relative, '/'-separated."""
    out = []
    for root, dirs, files in os.walk(folder):
        rel = Path(root).relative_to(folder)
        for d in list(dirs):
            full = Path(root) / d
            if full.is_symlink():  # not followed: a link is an entry of its own
                out.append((rel / d).as_posix())
                dirs.remove(d)
        out.extend((rel / f).as_posix() for f in files)
        if not dirs and not files and rel != Path("."):
            out.append(rel.as_posix() + "/")
    return sorted(out)


def read_marker(folder: str | Path) -> dict | None:
    """The marker of a folder output (None when there is none or it is not readable)."""
    try:
        data = json.loads((Path(folder) / MARKER).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and isinstance(data.get("files"), list) else None


def write_marker(folder: str | Path, command: str, nested: Iterable[str] = ()) -> None:
    """Mark ``folder`` as the output of ``command``: the marker lists every file in it (for a
    folder output complete before it is moved into place) and the ``nested`` outputs it is made
    of, each a sub-folder written (and marked) by a command of its own, listed as 'name/'
    (the demo's dataset and runs, a batch's runs: each is checked by its own marker when
    replaced)."""
    from .. import __version__
    folder = Path(folder)
    nested = sorted(n.rstrip("/") + "/" for n in nested)
    files = [f for f in _tree(folder) if f != MARKER and not any(f.startswith(n) for n in nested)]
    (folder / MARKER).write_text(json.dumps({"command": command, "vigraph": __version__,
                                             "files": nested + files}, indent=1) + "\n", encoding="utf-8")


def open_folder(target: str | Path, command: str, nested: Iterable[str], inputs: Iterable = (),
                flag: str = "--out", continues: bool = False) -> Path:
    """A folder that ``command`` fills output by output (the demo, a batch): checked as an
    output that may be continued (check_output with overwrite), created, and marked with its
    ``nested`` outputs before anything is written into it; ``continues`` as :func:`check_output`'s."""
    target = check_output(target, command, True, inputs, flag=flag, continues=continues)
    target.mkdir(parents=True, exist_ok=True)
    if read_marker(target) is None:
        write_marker(target, command, nested)
    return target


def _folder_owner_error(folder: Path, command: str, rule: str) -> str | None:
    """Why the folder ``folder`` is not a previous output of ``command`` (None: it is); ``rule``
    says what the command replaces (:func:`check_output`)."""
    marker = read_marker(folder)
    if marker is None:
        return (f"{folder} was not written by `vigraph {command}` (it has no {MARKER}): {rule}; "
                f"choose another path")
    if marker.get("command") != command:
        return (f"{folder} is the output of `vigraph {marker.get('command')}`, not of `vigraph {command}`: "
                f"{rule}; choose another path")
    listed = set(marker["files"]) | {MARKER}
    nested = tuple(f for f in listed if f.endswith("/"))  # sub-outputs: checked by their own markers
    foreign = [f for f in _tree(folder) if f not in listed and not f.startswith(nested)]
    if foreign:
        more = f" and {len(foreign) - 1} more" if len(foreign) > 1 else ""
        return (f"{folder} holds {foreign[0]}{more}, which `vigraph {command}` did not write: "
                f"refusing to replace it; move that away or choose another path")
    return None


# --- the register of file outputs -------------------------------------------------------

def state_dir() -> Path:
    """Where the register of file outputs lives."""
    if os.environ.get("VIGRAPH_STATE_DIR"):
        return Path(os.environ["VIGRAPH_STATE_DIR"])
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "vigraph"


def _fingerprint(path: Path) -> list:
    """Size and modification time of a file, or of every file in a folder (a ROS 2 bag)."""
    if path.is_dir():
        return [[f, (path / f).stat().st_size, (path / f).stat().st_mtime_ns] for f in _tree(path)
                if not f.endswith("/")]
    st = path.stat()
    return [st.st_size, st.st_mtime_ns]


@contextlib.contextmanager
def _register() -> Iterator[dict]:
    """The register (path -> {command, fingerprint}) under an exclusive lock; saved on exit."""
    import fcntl
    d = state_dir()
    d.mkdir(parents=True, exist_ok=True)
    with open(d / (_REGISTER + ".lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            data = json.loads((d / _REGISTER).read_text())
            if not isinstance(data, dict):
                data = {}
        except (OSError, ValueError):
            data = {}
        before = json.dumps(data, sort_keys=True)
        yield data
        if json.dumps(data, sort_keys=True) != before:
            fd, tmp = tempfile.mkstemp(dir=d, prefix=f".{_REGISTER}.", suffix=".tmp")
            with os.fdopen(fd, "w") as fh:
                json.dump(data, fh, indent=1)
            os.replace(tmp, d / _REGISTER)


def register_path(path: str | Path, command: str) -> None:
    """Record ``path`` (just written by ``command``) in the register, so that the same command's
    ``--overwrite`` may replace it; entries of files that are gone are dropped. A register that
    cannot be written only means a later --overwrite is refused."""
    p = _resolved(path)
    try:
        with _register() as reg:
            for k in [k for k in reg if not Path(k).exists()]:
                del reg[k]
            reg[str(p)] = {"command": command, "fingerprint": _fingerprint(p)}
    except OSError:
        pass


def _path_owner_error(path: Path, command: str, rule: str) -> str | None:
    """Why the file (or bag folder) ``path`` is not a previous output of ``command``."""
    try:
        with _register() as reg:
            entry = reg.get(str(_resolved(path)))
    except OSError:
        entry = None
    if entry is None or entry.get("command") != command:
        return f"{path} was not written by `vigraph {command}`: {rule}; choose another path"
    if entry.get("fingerprint") != _fingerprint(path):
        return f"{path} has changed since `vigraph {command}` wrote it: refusing to replace it; choose another path"
    return None


# --- the check --------------------------------------------------------------------------

def remove_stale(target: Path) -> list[Path]:
    """Remove the temporary siblings of ``target`` that a killed command left (the kernel's
    out-of-memory killer, SIGKILL: no clean-up ran): ``.<target>.<pid>.<random>.tmp``, a
    folder of atomic.atomic_directory or a file of atomic.atomic_write, and a replaced
    output's ``.<target>.old-<pid>`` once ``target`` is in place, each of a process that is
    gone. Another live command's are kept; so is an old output whose replacement never
    arrived (killed between the two renames: it is all there is)."""
    removed = []
    prefix = f".{target.name}."
    for p in target.parent.glob(f".{glob.escape(target.name)}.*"):
        m = re.fullmatch(r"(\d+)\.[^.]+\.tmp|old-(\d+)", p.name[len(prefix):])
        if m is None or (m[2] and not target.exists()):
            continue
        pid = m[1] or m[2]
        if p.is_symlink() or _alive(int(pid)):
            continue
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
        removed.append(p)
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def check_output(target: str | Path, command: str, overwrite: bool = False, inputs: Iterable = (),
                 kind: str = "folder", flag: str = "--out", continues: bool = False) -> Path:
    """The rule of the module docstring for ``target``, an output of ``vigraph command`` of
    ``kind`` 'folder' (marked, :func:`write_marker`) or 'file' (registered, :func:`register_path`;
    a ROS 2 bag folder is one); returns ``target`` as a Path or raises VigraphError.
    ``continues``: the command carries on its own previous output (vigraph batch: no
    --overwrite to name). A refused target inside an input's folder says so: what is there may
    be the user's data, and no message advises removing anything."""
    target = Path(target)
    inputs = [i for i in inputs if i is not None]
    refuse_inputs(target, inputs, flag)
    if kind == "file":  # once per command's file (a folder's: atomic_directory), not per write
        remove_stale(target)
    if not target.exists() and not target.is_symlink():
        return target
    if target.is_symlink():
        raise VigraphError(f"{flag} {target} is a symbolic link: refusing to write over it")
    if kind == "folder":
        if not target.is_dir():
            raise VigraphError(f"{flag} {target} is a file, not a folder: choose another {flag}")
        if not any(target.iterdir()):
            return target
    elif not overwrite:
        raise VigraphError(f"{flag} {target} already exists (--overwrite replaces a previous output "
                           f"of `vigraph {command}`)")
    if not overwrite:
        raise VigraphError(f"{flag} {target} already exists and is not empty (choose another {flag}, or "
                           f"pass --overwrite to replace a previous output of `vigraph {command}`)")
    rule = ("it continues only a previous output of the same command" if continues
            else "--overwrite replaces only a previous output of the same command")
    why = (_folder_owner_error(target, command, rule) if kind == "folder"
           else _path_owner_error(target, command, rule))
    if why:
        holder = next((i for i in inputs if _is_within(_resolved(target), _resolved(i))), None)
        if holder is not None:
            raise VigraphError(f"{flag} {target} is inside an input of this command ({holder}) and was not "
                               f"written by `vigraph {command}`: refusing to replace it; choose another {flag}")
        raise VigraphError(why)
    return target
