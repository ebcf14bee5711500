"""Stretches of an IMU stream that were not measured - gaps (a USB IMU dropping packets) and
readings clipped at the sensor's range - found, filled and given an honest uncertainty.

A gap is an interval between consecutive samples longer than IMU_GAP_PERIODS nominal periods
(the median interval); a clipped stretch is a run of at least CLIP_MIN_RUN consecutive samples
of one axis at that axis's extreme value over the stream (a plateau real motion does not make:
a saturated sensor repeats its limit), when the extreme is beyond what CLIP_MIN_RANGE says no
IMU clips below.

Across a gap the readings are filled in on the nominal grid by the straight line between the
samples on either side (so every integrator steps across it as across measured readings; a
cubic through samples a gap apart would swing wildly), and a clipped run keeps its clipped
readings (a lower bound of the truth). Neither is a measurement: the true readings depart from
the fill by an amount nobody saw. That departure's 1-sigma (``accel_sigma``, ``gyro_sigma``) is
measured from the stream itself around the stretch: the RMS departure of the readings from the
same straight-line fill over windows of the stretch's length T on either side (the 90th
percentile of the windows, DEPARTURE_QUANTILE). A departure that stays near sigma over T
integrates to a velocity error sigma T; white noise of density sigma sqrt(T) gives the same
over T, so the back-ends integrate the stretch with the noise densities raised to

    n_eff^2 = n^2 + sigma^2 T          (per second of the stretch)

(types.ImuGap; the MSCKF's propagation, the smoother's preintegration), and the closed form
refuses a window that contains one (reason ``imu_gap``). Where frames keep coming, vision
carries the estimate across; pipeline.py decides what a gap too long for that becomes (a new
segment, initialised again after it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .types import ImuGap, ImuSamples

# An interval longer than this many nominal sample periods is a gap (io/dataset.py warns of
# the same).
IMU_GAP_PERIODS = 3.0
# A clipped axis repeats its limit for at least this many samples in a row ...
CLIP_MIN_RUN = 3
# ... at an extreme this far above what any IMU clips at (the smallest ranges on sale: +-2 g,
# +-125 deg/s; a plateau below them is something else, e.g. a stream at rest quantised).
CLIP_MIN_RANGE = {"accel": 2 * 9.80665 * 0.99, "gyro": np.radians(125.0) * 0.99}
# Samples within this fraction of the extreme count as at it.
CLIP_TOL = 1e-6
# The quantile of the windows' departures taken as the stretch's sigma, and how far on either
# side the windows reach [stretch lengths], at least DEPARTURE_MIN_REACH_S.
DEPARTURE_QUANTILE = 0.9
DEPARTURE_REACH = 3.0
DEPARTURE_MIN_REACH_S = 1.0
DEPARTURE_MAX_WINDOWS = 60


@dataclass(frozen=True)
class Stretch:
    """A stretch not measured: ``kind`` 'gap' or 'clipped', from t0_ns to t1_ns (the samples on
    either side of it: measured)."""

    kind: str
    t0_ns: int
    t1_ns: int

    @property
    def length_s(self) -> float:
        """Its length [s]."""
        return (self.t1_ns - self.t0_ns) * 1e-9


def nominal_period_ns(imu: ImuSamples) -> float:
    """The stream's nominal sample period [ns]: its median interval."""
    return float(np.median(np.diff(imu.t_ns))) if len(imu) > 1 else 0.0


def find_gaps(imu: ImuSamples) -> list[Stretch]:
    """The gaps of the stream: intervals longer than IMU_GAP_PERIODS nominal periods."""
    if len(imu) < 3:
        return []
    dt = np.diff(imu.t_ns)
    big = np.flatnonzero(dt > IMU_GAP_PERIODS * nominal_period_ns(imu))
    return [Stretch("gap", int(imu.t_ns[i]), int(imu.t_ns[i + 1])) for i in big]


def find_clipped(imu: ImuSamples) -> list[Stretch]:
    """The stretches where a sensor axis sat at its range (module docstring), merged over axes;
    each from the last sample before the run to the first after it."""
    n = len(imu)
    clipped = np.zeros(n, bool)
    for name, x in (("accel", imu.accel), ("gyro", imu.gyro)):
        for k in range(3):
            a = np.abs(x[:, k])
            top = float(a.max(initial=0.0))
            if top < CLIP_MIN_RANGE[name]:
                continue
            at = a >= top * (1 - CLIP_TOL)
            clipped |= at & _runs_at_least(at, CLIP_MIN_RUN)
    out = []
    i = 0
    while i < n:
        if not clipped[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and clipped[j + 1]:
            j += 1
        out.append(Stretch("clipped", int(imu.t_ns[max(i - 1, 0)]), int(imu.t_ns[min(j + 1, n - 1)])))
        i = j + 1
    return out


def _runs_at_least(mask: np.ndarray, k: int) -> np.ndarray:
    """The samples of ``mask`` that belong to a run of at least ``k`` consecutive True."""
    out = np.zeros_like(mask)
    i, n = 0, len(mask)
    while i < n:
        if mask[i]:
            j = i
            while j + 1 < n and mask[j + 1]:
                j += 1
            if j - i + 1 >= k:
                out[i:j + 1] = True
            i = j + 1
        else:
            i += 1
    return out


def departure_sigma(imu: ImuSamples, t0_ns: int, t1_ns: int, skip=()) -> tuple[float, float]:
    """(accel_sigma [m/s^2], gyro_sigma [rad/s]): how far the readings depart, 1-sigma per axis,
    from the straight line between two samples a stretch's length apart, measured on the stream
    around [t0_ns, t1_ns] (module docstring); ``skip``: other stretches not to measure on."""
    T = t1_ns - t0_ns
    reach = max(DEPARTURE_REACH * T, DEPARTURE_MIN_REACH_S * 1e9)
    t = imu.t_ns
    lo, hi = int(np.searchsorted(t, t0_ns - reach)), int(np.searchsorted(t, t1_ns + reach, side="right"))
    starts = [s for s in range(lo, hi) if (t[s] + T <= t0_ns or t[s] >= t1_ns) and t[s] + T <= t[hi - 1]]
    starts = [s for s in starts if not any(a.t0_ns < t[s] + T and a.t1_ns > t[s] for a in skip)]
    if len(starts) > DEPARTURE_MAX_WINDOWS:
        starts = [starts[i] for i in np.linspace(0, len(starts) - 1, DEPARTURE_MAX_WINDOWS).astype(int)]
    dev = {"accel": [], "gyro": []}
    for s in starts:
        e = int(np.searchsorted(t, t[s] + T, side="right")) - 1
        if e - s < 2:
            continue
        u = ((t[s:e + 1] - t[s]) / max(t[e] - t[s], 1))[:, None]
        for name, x in (("accel", imu.accel), ("gyro", imu.gyro)):
            line = x[s] + u * (x[e] - x[s])
            dev[name].append(float(np.sqrt(np.mean((x[s:e + 1] - line) ** 2))))
    return tuple(float(np.quantile(dev[n], DEPARTURE_QUANTILE)) if dev[n] else 0.0 for n in ("accel", "gyro"))


def filled(imu: ImuSamples, stretches: list[Stretch]) -> ImuSamples:
    """The stream with each gap filled on the nominal grid by the straight line between the
    samples either side, a clipped stretch keeping its readings, and each recorded as an ImuGap
    with its departure sigma (module docstring)."""
    if not stretches:
        return imu
    period = nominal_period_ns(imu)
    t, w, a = [imu.t_ns], [imu.gyro], [imu.accel]
    gaps = []
    for s in sorted(stretches, key=lambda s: s.t0_ns):
        sa, sg = departure_sigma(imu, s.t0_ns, s.t1_ns, skip=stretches)
        gaps.append(ImuGap(s.t0_ns, s.t1_ns, sa, sg))
        if s.kind != "gap":
            continue
        n = int(round((s.t1_ns - s.t0_ns) / period)) - 1
        if n <= 0:
            continue
        i0 = int(np.searchsorted(imu.t_ns, s.t0_ns))
        tq = s.t0_ns + np.round(np.arange(1, n + 1) * (s.t1_ns - s.t0_ns) / (n + 1)).astype(np.int64)
        u = ((tq - s.t0_ns) / (s.t1_ns - s.t0_ns))[:, None]
        t.append(tq)
        w.append(imu.gyro[i0] + u * (imu.gyro[i0 + 1] - imu.gyro[i0]))
        a.append(imu.accel[i0] + u * (imu.accel[i0 + 1] - imu.accel[i0]))
    t = np.concatenate(t)
    order = np.argsort(t, kind="stable")
    return ImuSamples(t[order], np.concatenate(w)[order], np.concatenate(a)[order], tuple(_merged(gaps)))


def _merged(gaps: list[ImuGap]) -> list[ImuGap]:
    """Overlapping gaps (a gap inside a clipped stretch) as one, with the larger sigmas."""
    out = []
    for g in sorted(gaps, key=lambda g: g.t0_ns):
        if out and g.t0_ns < out[-1].t1_ns:
            p = out.pop()
            g = ImuGap(p.t0_ns, max(p.t1_ns, g.t1_ns), max(p.accel_sigma, g.accel_sigma),
                       max(p.gyro_sigma, g.gyro_sigma))
        out.append(g)
    return out


def raised_density(density: float, gaps_overlap: list, interval_s: float, which: str) -> float:
    """The white-noise density over an integration interval of ``interval_s`` [s] overlapping
    the gaps ``gaps_overlap`` ([(ImuGap, seconds inside)]: ImuSamples.gap_overlap): the
    variance nobody measured, sigma^2 T per second inside each (module docstring), spread over
    the interval; ``which`` 'accel' or 'gyro'."""
    extra = sum(getattr(g, f"{which}_sigma") ** 2 * g.length_s * inside for g, inside in gaps_overlap)
    return float(np.sqrt(density ** 2 + extra / max(interval_s, 1e-12)))


# A frame interval longer than this many median intervals is frames missing (io/dataset.py's
# frame-spacing note uses the same); the frames cover an IMU gap when none inside it is.
FRAME_GAP_MEDIANS = 3.0
# The streams start (end) apart when one starts (ends) this many frame intervals before the other.
STREAMS_APART_FRAMES = 2.0


@dataclass(frozen=True, eq=False)
class GapPlan:
    """What a run does with the stretches of its streams that are not measured
    (:func:`plan`): ``imu`` the stream with the bridged stretches filled in; ``segments`` the
    IMU spans [(t0_ns, t1_ns)] the run estimates one after the other (one: no gap splits it);
    ``report`` summary.json's ``gaps`` (each: t_s from the first frame, length_s, kind, what was
    done); ``streams`` summary.json's ``streams`` (where each stream starts and ends, and the
    frames the IMU does not cover); ``notes`` the warnings, one line each."""

    imu: ImuSamples
    segments: tuple
    report: tuple
    streams: dict
    notes: tuple


def plan(imu: ImuSamples, frame_t_ns: np.ndarray, max_gap_s: float, max_frame_gap_s: float = np.inf) -> GapPlan:
    """The gaps of both streams and clipped IMU readings, and what the run does with each: an IMU
    stretch up to ``max_gap_s`` that the frames cover is bridged (filled in, :func:`filled`);
    a longer one, or one without frames across it, splits the run into segments; frames missing
    while the IMU runs are bridged by the IMU (no vision there) up to ``max_frame_gap_s``, and
    split at beyond (the IMU alone drifts). Streams that start or end apart are named (the
    frames outside the IMU are not estimated)."""
    t_cam = np.asarray(frame_t_ns, np.int64)
    t0 = int(t_cam[0]) if len(t_cam) else int(imu.t_ns[0])
    rel = lambda t: round((int(t) - t0) * 1e-9, 3)  # noqa: E731
    dt_cam = np.diff(t_cam)
    med = float(np.median(dt_cam)) if len(dt_cam) else 0.0
    frame_holes = [(int(t_cam[i]), int(t_cam[i + 1])) for i in np.flatnonzero(dt_cam > FRAME_GAP_MEDIANS * med)] \
        if med > 0 else []
    report, notes, bridge, cuts = [], [], [], []
    for s in sorted(find_gaps(imu) + find_clipped(imu), key=lambda s: s.t0_ns):
        if s.t1_ns <= t_cam[0] or s.t0_ns >= t_cam[-1]:
            continue  # outside the frames: nothing estimated there
        what = "IMU gap" if s.kind == "gap" else "IMU clipped at its range"
        uncovered = [h for h in frame_holes if h[0] < s.t1_ns and h[1] > s.t0_ns]
        if s.length_s <= max_gap_s and not uncovered:
            bridge.append(s)
            report.append({"t_s": rel(s.t0_ns), "length_s": round(s.length_s, 4), "kind": what,
                           "done": "bridged: readings filled in with the uncertainty of what was not measured, the "
                                   "camera's frames carrying the estimate across"})
        else:
            why = (f"longer than imu.max_gap_s ({max_gap_s:g} s)" if s.length_s > max_gap_s
                   else f"no camera frame across it either ({(uncovered[0][1] - uncovered[0][0]) * 1e-9:.2f} s without)")
            cuts.append(s)
            report.append({"t_s": rel(s.t0_ns), "length_s": round(s.length_s, 4), "kind": what,
                           "done": f"segment boundary ({why}): the run ends a segment there and initialises again "
                                   "after it"})
    for h in frame_holes:
        if any(c.t0_ns < h[1] and c.t1_ns > h[0] for c in cuts) or h[1] <= imu.t_ns[0] or h[0] >= imu.t_ns[-1]:
            continue  # (the IMU's gap said it, or no IMU there)
        length = (h[1] - h[0]) * 1e-9
        if length <= max_frame_gap_s:
            done = f"bridged by the IMU alone: no vision for {length:.2f} s"
        else:
            cuts.append(Stretch("frames", *h))
            done = (f"segment boundary (longer than camera.max_gap_s ({max_frame_gap_s:g} s): the IMU alone drifts): "
                    "the run ends a segment there and initialises again after it")
        report.append({"t_s": rel(h[0]), "length_s": round(length, 4), "kind": "camera frames missing", "done": done})
    report.sort(key=lambda r: r["t_s"])
    cuts.sort(key=lambda c: c.t0_ns)
    for r in report:
        notes.append(f"{r['kind']} of {r['length_s'] * 1e3:.0f} ms at {r['t_s']:.2f} s: {r['done']}")
    segments, lo = [], int(imu.t_ns[0])
    for c in cuts:
        segments.append((lo, c.t0_ns))
        lo = c.t1_ns
    segments.append((lo, int(imu.t_ns[-1])))
    streams = _streams(imu, t_cam, med, rel, notes)
    return GapPlan(filled(imu, bridge), tuple(segments), tuple(report), streams, tuple(notes))


def _streams(imu: ImuSamples, t_cam: np.ndarray, med: float, rel, notes: list) -> dict:
    """summary.json's ``streams``; a note when they start or end apart."""
    out = {"frames_s": [rel(t_cam[0]), rel(t_cam[-1])] if len(t_cam) else None,
           "imu_s": [rel(imu.t_ns[0]), rel(imu.t_ns[-1])], "frames_without_imu": {}}
    if not len(t_cam):
        return out
    apart = STREAMS_APART_FRAMES * max(med, 1.0)
    before = int(np.sum(t_cam < imu.t_ns[0]))
    after = int(np.sum(t_cam > imu.t_ns[-1]))
    if imu.t_ns[0] - t_cam[0] > apart and before:
        s = (imu.t_ns[0] - t_cam[0]) * 1e-9
        out["frames_without_imu"]["before"] = {"frames": before, "seconds": round(s, 3)}
        notes.append(f"the IMU starts {s:.2f} s after the first camera frame: the {before} frames before it are not "
                     "estimated")
    if t_cam[-1] - imu.t_ns[-1] > apart and after:
        s = (t_cam[-1] - imu.t_ns[-1]) * 1e-9
        out["frames_without_imu"]["after"] = {"frames": after, "seconds": round(s, 3)}
        notes.append(f"the IMU ends {s:.2f} s before the last camera frame: the {after} frames after it are not "
                     "estimated")
    return out


# A frame with fewer tracked features than this sees nothing a back-end can use (a blackout, a
# lens covered, a blank wall).
BLIND_FEATURES = 5


def blind_stretches(frame_t_ns: np.ndarray, frame_idx: np.ndarray, first: int, last: int,
                    t_first_ns: int) -> list[dict]:
    """summary.json ``gaps`` entries for the stretches of frames [first, last] that saw (almost)
    nothing: runs of frames with fewer than BLIND_FEATURES tracked features lasting more than
    FRAME_GAP_MEDIANS median frame intervals (``frame_idx``: the tracks' frame of each
    observation; times from ``t_first_ns``). The IMU alone carried the estimate there."""
    t = np.asarray(frame_t_ns, np.int64)
    n = np.bincount(np.asarray(frame_idx, np.int64), minlength=len(t))
    med = float(np.median(np.diff(t[first:last + 1]))) if last > first else 0.0
    out, k = [], first
    while k <= last:
        if n[k] >= BLIND_FEATURES:
            k += 1
            continue
        e = k
        while e + 1 <= last and n[e + 1] < BLIND_FEATURES:
            e += 1
        end = t[min(e + 1, last)]
        length = (end - t[k]) * 1e-9
        if med > 0 and length > FRAME_GAP_MEDIANS * med * 1e-9:
            out.append({"t_s": round((int(t[k]) - int(t_first_ns)) * 1e-9, 3), "length_s": round(length, 4),
                        "kind": "camera blind (no features tracked)",
                        "done": f"bridged by the IMU alone: no vision for {length:.2f} s"})
        k = e + 1
    return out
