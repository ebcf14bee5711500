"""Progress bars: tqdm on a terminal, silent when stderr is not a TTY."""

from __future__ import annotations

import sys


def bar(iterable, desc: str = "", total: int | None = None):
    """Wrap an iterable in a tqdm bar when stderr is a terminal."""
    if not sys.stderr.isatty():
        return iterable
    from tqdm import tqdm
    return tqdm(iterable, desc=desc, total=total, leave=False, dynamic_ncols=True)


def counter(desc: str, total: int, initial: int = 0):
    """A tqdm bar to move by hand (``.n = ...; .refresh()``, then ``.close()``) when stderr is a
    terminal, else None."""
    if not sys.stderr.isatty():
        return None
    from tqdm import tqdm
    return tqdm(desc=desc, total=total, initial=initial, leave=False, dynamic_ncols=True)
