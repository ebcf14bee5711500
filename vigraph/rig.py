"""A rig of cameras (issue 45): the run's first camera and the others, their frames paired.

The run's clock and frames are the first camera's (``cameras[0]``). Each other camera is read
as a recording of its own (its calibration, stamps and tracks.csv, or its images:
vigraph.io.dataset) and its frames are paired with the first camera's by stamp, within PAIR_TOLERANCE of the first
camera's frame interval: an observation of frame k of camera n is then one of the first
camera's frame k (the same instant; one clock offset for the whole rig). A frame of camera n
with no partner is a frame of its own on the run's timeline (:func:`with_unpaired`; for a
camera with images only, when none of its frames pairs, the camera tracked on its own:
:func:`own_tracked`; when some do, its unpaired frames are left out and counted). A stereo
feature is one track id in every camera that sees it (the simulator's rigs; for a camera with
images only, the first camera's tracks found in its images, frontends/stereo.py:
:func:`matched_rig`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from .errors import DatasetError
from .types import CameraModel, FeatureTracks

# Two frames are one instant when their stamps differ by less than this share of the first
# camera's frame interval (a hardware-synchronised pair differs by microseconds).
PAIR_TOLERANCE = 0.1


def paired_frames(t_first: np.ndarray, t_other: np.ndarray, interval: float | None = None) -> np.ndarray:
    """(len(t_other),) the first camera's frame index paired with each frame of the other
    camera, -1 where none is within PAIR_TOLERANCE of the frame interval (``interval`` [ns];
    default: the median of ``t_first``'s) or a nearer frame of the other camera took it (the
    pairs are one-to-one)."""
    t_first = np.asarray(t_first, np.int64)
    t_other = np.asarray(t_other, np.int64)
    if len(t_first) == 0 or len(t_other) == 0:
        return np.full(len(t_other), -1, np.int64)
    if interval is None:
        interval = float(np.median(np.diff(t_first))) if len(t_first) > 1 else 1e9
    j = np.clip(np.searchsorted(t_first, t_other), 1, len(t_first) - 1) if len(t_first) > 1 else np.zeros(
        len(t_other), np.int64)
    if len(t_first) > 1:
        j = np.where(np.abs(t_first[j - 1] - t_other) <= np.abs(t_first[j] - t_other), j - 1, j)
    dt = np.abs(t_first[j] - t_other)
    out = np.where(dt < PAIR_TOLERANCE * interval, j, -1)
    # one-to-one: of two frames near the same first-camera frame, the nearer pairs
    order = np.lexsort((dt, out))
    dup = np.r_[False, (out[order][1:] == out[order][:-1]) & (out[order][1:] >= 0)]
    out[order[dup]] = -1
    return out


def on_first_frames(t_first: np.ndarray, tracks: FeatureTracks) -> tuple[FeatureTracks, int]:
    """(the other camera's ``tracks`` on the first camera's frames ``t_first``, how many of its
    frames with observations had no partner and were left out)."""
    pair = paired_frames(t_first, tracks.frame_t_ns)
    used = np.bincount(tracks.frame_idx, minlength=tracks.n_frames) > 0
    keep = pair[tracks.frame_idx] >= 0
    moved = FeatureTracks(np.asarray(t_first, np.int64), pair[tracks.frame_idx[keep]], tracks.track_id[keep],
                          tracks.uv[keep])
    return moved, int(np.sum(used & (pair < 0)))


def with_unpaired(first: FeatureTracks, others: list[FeatureTracks]
                  ) -> tuple[FeatureTracks, list[FeatureTracks], list[int]]:
    """(the first camera's tracks, each other camera's, on one timeline: the first camera's
    frames and, as frames of their own, the other cameras' frames with observations that pair
    with none of them; how many frames of each other camera were added). An unsynchronised
    rig's frames are then each their own instant, seen by the cameras that took them. The
    cameras are taken in turn, each paired (PAIR_TOLERANCE of the first camera's frame
    interval) with the timeline so far: two other cameras synchronised with each other share
    their added frames. Nothing to add: the first camera's tracks come back as they are."""
    t = np.asarray(first.frame_t_ns, np.int64)
    interval = float(np.median(np.diff(t))) if len(t) > 1 else 1e9
    added = []
    for tr in others:
        pair = paired_frames(t, tr.frame_t_ns, interval)
        used = np.bincount(tr.frame_idx, minlength=tr.n_frames) > 0
        added.append(int(np.sum(used & (pair < 0))))
        t = np.union1d(t, tr.frame_t_ns[used & (pair < 0)])

    def moved(tr: FeatureTracks) -> FeatureTracks:
        pair = paired_frames(t, tr.frame_t_ns, interval)
        keep = pair[tr.frame_idx] >= 0
        return FeatureTracks(t, pair[tr.frame_idx[keep]], tr.track_id[keep], tr.uv[keep])
    if len(t) > first.n_frames:
        own = np.searchsorted(t, first.frame_t_ns)  # the first camera's frames are on the timeline
        first = FeatureTracks(t, own[first.frame_idx], first.track_id, first.uv)
    return first, [moved(tr) for tr in others], added


def rig_only_frames(tracks: FeatureTracks, rig: tuple) -> np.ndarray | None:
    """(F,) bool: the frames the rig's other cameras see and the first camera does not; None
    when there are none (a monocular or synchronised run)."""
    if not rig or not all(isinstance(tr, FeatureTracks) for tr in [tracks] + [tr for _, tr in rig]):
        # (a stream's: its matched cameras see the first camera's frames only, and reading
        # the whole of it would wait for the tracker to finish)
        return None
    own = np.bincount(tracks.frame_idx, minlength=tracks.n_frames) > 0
    seen = np.zeros(tracks.n_frames, bool)
    for _, tr in rig:
        seen |= np.bincount(tr.frame_idx, minlength=tracks.n_frames) > 0
    alone = seen & ~own
    return alone if alone.any() else None


class StillSeen:
    """The tracks that count as seen in each frame, in order, when asking which ended: on an
    unsynchronised rig a track lives in either of a frame of its own (rig.with_unpaired) and the
    first camera's frame next to it, so when either of the two is a frame of its own the frame
    before's tracks count too. Without such frames, a frame's own tracks."""

    def __init__(self):
        self.before, self.alone_before = set(), False

    def __call__(self, seen: set, alone: bool) -> set:
        """The tracks that count as seen in this frame, which sees ``seen`` (``alone``: a frame
        of its own)."""
        out = seen | self.before if alone or self.alone_before else seen
        self.before, self.alone_before = seen, alone
        return out


@dataclass(frozen=True, eq=False)
class ImageCamera:
    """A rig's camera known by its images only (no tracks.csv): ``camera``, the recording that
    holds its images (``source``, a Dataset) and, per frame of the first camera, its paired
    frame (``partner``, -1: none). :func:`matched_rig` finds the first camera's features in it."""

    name: str
    camera: CameraModel
    source: object
    partner: np.ndarray


@dataclass(frozen=True, eq=False)
class OwnImageCamera:
    """A rig's camera known by its images only, none of whose frames pairs with the first
    camera's (an unsynchronised rig): ``camera`` and the recording that holds its images
    (``source``, a Dataset). :func:`own_tracked` tracks it on its own (its features, ids of its
    own), each of its frames then a frame of its own (:func:`with_unpaired`)."""

    name: str
    camera: CameraModel
    source: object


def own_tracked(rig: tuple, tracks: FeatureTracks, offset_s: float, klt, progress: bool = False
                ) -> tuple[tuple, FeatureTracks, list[str]]:
    """(``rig`` with each :class:`OwnImageCamera` replaced by (its camera, its own tracks: the
    KLT over its images, ids after every id before them, moved by the run's clock offset
    ``offset_s``), the first camera's ``tracks`` and every tracked camera's on one timeline
    (:func:`with_unpaired`), notes). A rig without one comes back as it is."""
    if not any(isinstance(e, OwnImageCamera) for e in rig):
        return rig, tracks, []
    from .frontends.klt import track_dataset
    rig, notes = list(rig), []
    next_id = int(max([tracks.track_id.max(initial=-1)] + [e[1].track_id.max(initial=-1) for e in rig
                                                             if isinstance(e, tuple)])) + 1
    for k, e in enumerate(rig):
        if isinstance(e, OwnImageCamera):
            own, _ = track_dataset(e.source, klt, progress)
            own = FeatureTracks(own.frame_t_ns, own.frame_idx, own.track_id + next_id, own.uv).shifted(offset_s)
            next_id = int(own.track_id.max(initial=next_id - 1)) + 1
            rig[k] = (e.camera, own)
            notes.append(f"{e.name}: none of its frames pairs with the first camera's: tracked on its own "
                         f"({own.n_observations} observations), each frame one of its own")
    rig, tracks, _ = on_one_timeline(tuple(rig), tracks)
    return rig, tracks, notes


def on_one_timeline(rig: tuple, tracks: FeatureTracks) -> tuple[tuple, FeatureTracks, dict[int, int]]:
    """(``rig`` with each camera read from its tracks (a (CameraModel, FeatureTracks) pair) on
    the timeline :func:`with_unpaired` makes with the first camera's ``tracks``, those tracks on
    it, {rig index: frames of that camera added}); the other entries as they are."""
    tracked = [k for k, e in enumerate(rig) if isinstance(e, tuple)]
    tracks, moved, added = with_unpaired(tracks, [rig[k][1] for k in tracked])
    rig = list(rig)
    for k, tr in zip(tracked, moved):
        rig[k] = (rig[k][0], tr)
    return tuple(rig), tracks, dict(zip(tracked, added))


def recording_cameras(source, calib=None) -> tuple[str, ...]:
    """The cameras a recording has beside cam0, in order: an ASL folder's mav0/camN (N >= 1)
    with a data.csv; a bag's camchain sections (``calib``) after cam0 (none without one)."""
    from pathlib import Path

    from .io.calibration import camchain_cameras
    from .io.rosbag import is_bag
    from .io.sensor_yaml import load_yaml
    if source is None or str(source) == "":
        return ()
    if is_bag(source):
        if calib is None:
            return ()
        try:
            return tuple(camchain_cameras(load_yaml(Path(calib), "camchain"))[1:])
        except DatasetError:
            return ()
    root = Path(source)
    mav0 = root / "mav0" if (root / "mav0").is_dir() else root
    if not mav0.is_dir():
        return ()
    found = [p.name for p in mav0.iterdir() if p.is_dir() and re.fullmatch(r"cam[1-9][0-9]*", p.name)
             and (p / "data.csv").is_file()]
    return tuple(sorted(found, key=lambda n: int(n[3:])))


def read_rig(source, names: tuple[str, ...], t_first: np.ndarray, calib=None, imu_calib=None, topics=None,
             gravity: float = 9.81, optional: bool = False, first_has_images: bool = True,
             own_frames: bool = False) -> tuple[tuple, list[str], tuple[str, ...]]:
    """((CameraModel, FeatureTracks on the first camera's frames), or an :class:`ImageCamera`
    for a camera with images and no tracks.csv (an :class:`OwnImageCamera` when none of its
    frames pairs with the first camera's), per camera of ``names`` (the rig's cameras after the
    first); notes; the names of the cameras in the rig) from the recording ``source``. A camera
    with neither, or with tracks none of whose frames pairs, is refused; with ``optional`` (the
    cameras found, not named: RunConfig.every_camera) it is left out with a note instead, as is
    one with images to match only when the first camera has none to match from
    (``first_has_images``). ``own_frames``: a camera's tracks come on its own frames, paired or
    not, and are not refused for pairing with none (for :func:`with_unpaired`: the first
    camera's tracks are known)."""
    rig, notes, kept = [], [], []
    for name in names:
        try:
            entry, note = _rig_camera(source, name, t_first, calib, imu_calib, topics, gravity, own_frames)
            if optional and isinstance(entry, ImageCamera) and not first_has_images:
                raise DatasetError(f"{name} has images only, and the first camera none to match them from "
                                   f"(only tracks.csv)", entry.source.frames_source)
        except DatasetError as e:
            if not optional:
                raise
            notes.append(f"{name} left out of the rig: {e}")
            continue
        rig.append(entry)
        kept.append(name)
        notes += note
    return tuple(rig), notes, tuple(kept)


def _rig_camera(source, name: str, t_first: np.ndarray, calib, imu_calib, topics, gravity: float,
                own_frames: bool = False):
    """(the rig's entry for camera ``name``: read_rig's, its notes)."""
    from .io.dataset import read_dataset
    notes = []
    ds = read_dataset(source, calib=calib, imu_calib=imu_calib, topics=topics, gravity=gravity,
                      needs=("camera",), camera=name, warn=False)
    if ds.tracks is None:
        if not ds.has_images:
            raise DatasetError(f"{name} has neither tracks.csv nor images", ds.frames_source)
        partner = np.full(len(t_first), -1, np.int64)
        pair = paired_frames(t_first, ds.frame_t_ns)
        partner[pair[pair >= 0]] = np.flatnonzero(pair >= 0)
        if not (partner >= 0).any():  # an unsynchronised camera: tracked on its own
            return OwnImageCamera(name, ds.camera, ds), notes
        return ImageCamera(name, ds.camera, ds, partner), notes
    if own_frames:
        if ds.tracks.n_observations == 0:
            raise DatasetError(f"{name}'s tracks.csv has no observation", ds.frames_source)
        return (ds.camera, ds.tracks), notes
    tracks, unpaired = on_first_frames(t_first, ds.tracks)
    if tracks.n_observations == 0:
        raise DatasetError(f"none of {name}'s frames has a partner among the first camera's (stamps within "
                           f"{PAIR_TOLERANCE:g} of a frame interval)", ds.frames_source)
    if unpaired:
        notes.append(f"{ds.frames_source}: {unpaired} of {name}'s frames have no partner among the first "
                     f"camera's and are left out")
    return (ds.camera, tracks), notes


def matched_rig(first, tracks: FeatureTracks, rig: tuple, klt, progress: bool = False) -> tuple:
    """``rig`` with every :class:`ImageCamera` replaced by (its camera, the first camera's
    ``tracks`` found in its images: frontends/stereo.matched_tracks, each frame's observations
    matched into the paired frame, the same track ids). ``first``: the first camera's Dataset
    (its images and camera); ``klt``: the tracker's KltConfig (window, pyramid, border, CLAHE)."""
    if not any(isinstance(e, ImageCamera) for e in rig):
        return rig
    from .frontends.stereo import matched_tracks
    if not first.has_images:
        raise DatasetError("the rig's other cameras are matched from the first camera's images, and it has none "
                           "(only tracks.csv)", first.frames_source)
    return tuple((e.camera, matched_tracks(first, tracks, e.source, e.camera, e.partner, klt, progress, e.name))
                 if isinstance(e, ImageCamera) else e for e in rig)
