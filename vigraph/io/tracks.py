"""The pre-tracked features file ``mav0/cam0/tracks.csv`` (docs/architecture.md)::

    #timestamp [ns],track_id,u [px],v [px]
    1403715524907143168,0,735.2076,37.3847

u, v are RAW (distorted) cam0 pixels; timestamps are cam0 frame times (non-decreasing, many
rows per frame); a (frame, track) pair occurs once; a track id is never reused.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..types import FeatureTracks
from .atomic import atomic_write
from .table import read_table

TRACKS_HEADER = "#timestamp [ns],track_id,u [px],v [px]"


def read_tracks(path: str | Path, frame_t_ns: np.ndarray | None = None) -> FeatureTracks:
    """Read tracks.csv.

    Parameters
    ----------
    path : the file.
    frame_t_ns : the camera frame times (cam0/data.csv); every row's timestamp must be one of
        them. None: the frames are the distinct timestamps of the file.
    """
    path = Path(path)
    table = read_table(path, 4, int_cols=(0, 1), what="tracks file", strictly_increasing=False)
    t = table.ints[:, 0]
    tid = table.ints[:, 1]
    if frame_t_ns is None:
        frame_t_ns = np.unique(t)
    frame_t_ns = np.asarray(frame_t_ns, dtype=np.int64)
    idx = np.searchsorted(frame_t_ns, t)
    idx_c = np.minimum(idx, len(frame_t_ns) - 1)
    unknown = frame_t_ns[idx_c] != t
    if np.any(unknown):
        row = int(np.argmax(unknown))
        raise table.error(row, f"timestamp {t[row]} is not a cam0 frame time (cam0/data.csv)")
    # duplicates of (frame, track): rows are time-sorted, so look within each frame
    order = np.lexsort((tid, idx_c))
    same = (np.diff(idx_c[order]) == 0) & (np.diff(tid[order]) == 0)
    if np.any(same):
        row = int(max(order[np.argmax(same)], order[np.argmax(same) + 1]))
        raise table.error(row, f"track {tid[row]} appears twice at timestamp {t[row]}")
    return FeatureTracks(frame_t_ns, idx_c, tid, table.floats)


def write_tracks(path: str | Path, tracks: FeatureTracks) -> None:
    """Write tracks.csv atomically, sorted by frame then track id."""
    with atomic_write(path) as fh:
        fh.write(TRACKS_HEADER + "\n")
        t = tracks.frame_t_ns[tracks.frame_idx]
        lines = [f"{a},{b},{u:.9f},{v:.9f}\n" for a, b, (u, v) in zip(t, tracks.track_id, tracks.uv)]
        fh.writelines(lines)
