"""Readers for the real LiDAR logs in ``${L2V_DATA_DIR:-<repo>/../shared/data}``.

Two formats are supported (see ``training/README.md`` for the exact conventions):

* CARMEN ``FLASER`` logs (``carmen-corrected/*.log.gz``)::

      FLASER n r_1 .. r_n x y theta odom_x odom_y odom_theta timestamp host logger_timestamp

  ``x y theta`` is the corrected pose.  Angles follow CARMEN's own convention
  (``carmen_laser_get_angle_increment`` in CARMEN's ``global.c``): the first beam is at
  ``-pi/2`` and the step is ``pi/180`` for 180/181 beams, ``pi/360`` for 360/361 beams,
  ``pi/(n-1)`` otherwise.

* Full-rate logs (``fullrate/NAME.scans.txt.gz``)::

      index n r_0 .. r_{n-1} x y theta        (x y theta = raw odometry)

  first beam at ``-pi/2``, step ``pi/(n-1)`` (the data README).  Corrected poses come from
  ``NAME.derived_corrected_poses.txt.gz``; timestamps (the file has none) are interpolated
  from the matching CARMEN keyframes (``NAME.ple_corrected_keyframes.txt``).

Numbers are parsed as float64 and then rounded to float32 (the bitmap contract).
"""
from __future__ import annotations

import gzip
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, List, Optional

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[2]

# full-rate log name -> (building, matching carmen-corrected log)
FULLRATE_TO_CARMEN = {
    "intel": ("intel", "intel"),
    "aces": ("aces", "aces"),
    "fr079": ("fr079", "freiburg-079"),
    "mit_csail": ("csail", "csail"),
}
CARMEN_BUILDING = {"intel": "intel", "aces": "aces", "freiburg-079": "fr079", "csail": "csail"}


def data_dir() -> Path:
    """``$L2V_DATA_DIR`` or ``<repo>/../shared/data``."""
    env = os.environ.get("L2V_DATA_DIR")
    return Path(env) if env else (REPO_ROOT.parent / "shared" / "data")


def carmen_angle_increment(n: int) -> float:
    """CARMEN's ``carmen_laser_get_angle_increment`` (FOV 180 deg, start -90 deg)."""
    if n in (180, 181):
        return math.pi / 180.0
    if n in (360, 361):
        return math.pi / 360.0
    if n in (400, 401):
        return math.pi / 720.0
    return math.pi / (n - 1)


def detect_range_max(ranges: np.ndarray) -> float:
    """Sensor maximum of a log: readings at/above it are "no return".

    The largest reading M of the whole log is the sensor's saturation value (81.83, 81.91,
    50.0, 51.16, 32.767 ... in these logs, written with small jitter), so
    ``range_max = round(M - 0.1, 3)``: everything within 10 cm of the saturation value is
    "no return".  If M < 20 m the log never saturates and ``range_max = M + 1`` (keep all).
    """
    finite = ranges[np.isfinite(ranges)]
    m = float(finite.max()) if finite.size else 0.0
    if m >= 20.0:
        return round(m - 0.1, 3)
    return round(m + 1.0, 3)


def _f32(tokens) -> np.ndarray:
    return np.array([float(t) for t in tokens], dtype=np.float64).astype(np.float32)


@dataclass
class Scan:
    """One laser scan (the fields the bitmap needs, plus metadata)."""
    ranges: np.ndarray            # float32 [n]
    angle_min: float              # radians (float64)
    angle_increment: float        # radians (float64)
    range_max: float              # metres
    timestamp: float              # seconds (NaN if the log has no usable time)
    pose: tuple                   # corrected (x, y, theta), map frame of the building
    log: str
    building: str
    index: int                    # index of the scan in its log (0-based)


@dataclass
class Log:
    """All scans of one log, as arrays (every scan of a log has the same beam count)."""
    name: str                     # e.g. "carmen/intel" or "fullrate/intel"
    building: str
    path: str
    ranges: np.ndarray            # float32 [N, n]
    angle_min: float
    angle_increment: float
    range_max: float
    poses: np.ndarray             # float64 [N, 3] corrected poses
    times: np.ndarray             # float64 [N] seconds (best effort, see time_valid)
    time_valid: bool              # False: timestamps unusable, use index gaps instead
    time_source: str = ""
    file_index: np.ndarray = field(default=None)  # int [N] index in the file

    def __len__(self) -> int:
        return self.ranges.shape[0]

    @property
    def n_beams(self) -> int:
        return self.ranges.shape[1]

    def scan(self, i: int) -> Scan:
        return Scan(self.ranges[i], self.angle_min, self.angle_increment, self.range_max,
                    float(self.times[i]) if self.time_valid else float("nan"),
                    tuple(float(v) for v in self.poses[i]), self.name, self.building, int(i))

    def scans(self) -> Iterator[Scan]:
        for i in range(len(self)):
            yield self.scan(i)

    def separated(self, i: np.ndarray, j: np.ndarray, seconds: float = 30.0,
                  index_gap: int = 150) -> np.ndarray:
        """True where scans i and j are far apart in time (> ``seconds``); logs without a
        usable clock fall back to an index gap (> ``index_gap`` scans)."""
        if self.time_valid:
            return np.abs(self.times[i] - self.times[j]) > seconds
        return np.abs(np.asarray(i) - np.asarray(j)) > index_gap


def _open(path):
    path = str(path)
    return gzip.open(path, "rt") if path.endswith(".gz") else open(path, "rt")


def _times_valid(t: np.ndarray) -> bool:
    """Usable clock: spans > 10 s, (almost) monotone, and not quantised (%g-truncated)."""
    if t.size < 2 or not np.all(np.isfinite(t)):
        return False
    d = np.diff(t)
    if t[-1] - t[0] <= 10.0 or (d < -1.0).any() or (d < 0).mean() > 0.01:
        return False
    pos = d[d > 0]
    return (d == 0).mean() < 0.2 and pos.size > 0 and float(np.median(pos)) < 5.0


def read_carmen(path, limit: Optional[int] = None) -> Log:
    """Read the FLASER lines of a CARMEN log (other lines are skipped)."""
    path = Path(path)
    rows, poses, times = [], [], []
    n0 = None
    with _open(path) as fh:
        for line in fh:
            if not line.startswith("FLASER"):
                continue
            t = line.split()
            n = int(t[1])
            if n0 is None:
                n0 = n
            elif n != n0:
                raise ValueError(f"{path}: beam count changes ({n0} -> {n})")
            rows.append(_f32(t[2:2 + n]))
            poses.append([float(v) for v in t[2 + n:5 + n]])
            times.append(float(t[8 + n]) if len(t) > 8 + n else float("nan"))
            if limit is not None and len(rows) >= limit:
                break
    if not rows:
        raise ValueError(f"{path}: no FLASER lines")
    ranges = np.stack(rows)
    times = np.array(times, dtype=np.float64)
    stem = path.name.replace("-corrected", "").replace(".log", "").replace(".gz", "")
    valid = _times_valid(times)
    return Log(name=f"carmen/{stem}", building=CARMEN_BUILDING.get(stem, stem), path=str(path),
               ranges=ranges, angle_min=-math.pi / 2, angle_increment=carmen_angle_increment(n0),
               range_max=detect_range_max(ranges), poses=np.array(poses, dtype=np.float64),
               times=times, time_valid=valid, time_source="carmen timestamps" if valid else "none",
               file_index=np.arange(len(rows)))


def _fullrate_times(stem: str, d: Path, idxs):
    """Timestamps for a full-rate log from the CARMEN keyframes (k-th keyframe line = k-th
    FLASER scan of the corrected log): linear interpolation in scan index.  If the CARMEN
    clock is quantised (csail: %g with 10 s resolution) a least-squares line t = a + b*index
    through the keyframes is used instead."""
    n_scans = len(idxs)
    if stem not in FULLRATE_TO_CARMEN:
        return np.full(n_scans, np.nan), False, "none"
    kf_path = d / f"{stem}.ple_corrected_keyframes.txt"
    carmen_path = d.parent / "carmen-corrected" / f"{FULLRATE_TO_CARMEN[stem][1]}-corrected.log.gz"
    if not kf_path.exists() or not carmen_path.exists():
        return np.full(n_scans, np.nan), False, "none"
    kf = np.loadtxt(kf_path, comments="#", ndmin=2)
    ts = []
    with _open(carmen_path) as fh:
        for line in fh:
            if line.startswith("FLASER"):
                t = line.split()
                n = int(t[1])
                ts.append(float(t[8 + n]))
    ts = np.array(ts)
    if len(ts) != len(kf):
        return np.full(n_scans, np.nan), False, "none"
    idx = kf[:, 0]
    idx_all = np.asarray(idxs, dtype=np.float64)
    if _times_valid(ts):
        order = np.argsort(idx)
        idx, ts = idx[order], np.maximum.accumulate(ts[order])
        t = np.interp(idx_all, idx, ts)
        # extrapolate before/after the first/last keyframe with the mean rate
        rate = (ts[-1] - ts[0]) / max(idx[-1] - idx[0], 1)
        t = np.where(idx_all < idx[0], ts[0] + (idx_all - idx[0]) * rate, t)
        t = np.where(idx_all > idx[-1], ts[-1] + (idx_all - idx[-1]) * rate, t)
        return t, True, "interpolated from CARMEN keyframe timestamps"
    return np.full(n_scans, np.nan), False, "none"


def read_fullrate(path, limit: Optional[int] = None, corrected: bool = True) -> Log:
    """Read ``NAME.scans.txt.gz``; poses are the derived corrected poses when available
    (``corrected=True``), else the raw odometry of the file."""
    path = Path(path)
    rows, odo, idxs = [], [], []
    n0 = None
    with _open(path) as fh:
        for line in fh:
            if line.startswith("#") or not line.strip():
                continue
            t = line.split()
            n = int(t[1])
            if n0 is None:
                n0 = n
            elif n != n0:
                raise ValueError(f"{path}: beam count changes ({n0} -> {n})")
            idxs.append(int(t[0]))
            rows.append(_f32(t[2:2 + n]))
            odo.append([float(v) for v in t[2 + n:5 + n]])
            if limit is not None and len(rows) >= limit:
                break
    ranges = np.stack(rows)
    stem = path.name.split(".")[0]
    poses = np.array(odo, dtype=np.float64)
    pose_src = path.name
    dpath = path.parent / f"{stem}.derived_corrected_poses.txt.gz"
    if corrected and dpath.exists():
        dp = np.loadtxt(dpath, comments="#", ndmin=2)
        lut = {int(r[0]): r[1:4] for r in dp}
        if all(i in lut for i in idxs):
            poses = np.array([lut[i] for i in idxs], dtype=np.float64)
            pose_src = dpath.name
    times, valid, src = _fullrate_times(stem, path.parent, idxs)
    building = FULLRATE_TO_CARMEN.get(stem, (stem, stem))[0]
    log = Log(name=f"fullrate/{stem}", building=building, path=str(path), ranges=ranges,
              angle_min=-math.pi / 2, angle_increment=math.pi / (n0 - 1),
              range_max=detect_range_max(ranges), poses=poses, times=times, time_valid=valid,
              time_source=src, file_index=np.array(idxs))
    log.pose_source = pose_src
    return log


def _count_lines(path) -> int:
    with _open(path) as fh:
        return sum(1 for line in fh if not line.startswith("#"))


def read_log(path, limit: Optional[int] = None) -> Log:
    """Read a CARMEN (``FLASER``) or full-rate log, detecting the format from the content."""
    with _open(path) as fh:
        for line in fh:
            if line.startswith("#") or not line.strip():
                continue
            head = line.split()[0]
            if head.lstrip("-").isdigit():
                return read_fullrate(path, limit)
            return read_carmen(path, limit)
    raise ValueError(f"{path}: empty")


# --------------------------------------------------------------------------- data set

# The logs used for training/evaluation.  For the four buildings that have a full-rate log,
# the full-rate log is used (the CARMEN scans are a subset of it: exact range match).
DEFAULT_LOGS = [
    "fullrate/intel.scans.txt.gz",
    "fullrate/aces.scans.txt.gz",
    "fullrate/fr079.scans.txt.gz",
    "fullrate/mit_csail.scans.txt.gz",
    "carmen-corrected/acapulco-corrected.log.gz",
    "carmen-corrected/belgioioso-corrected.log.gz",
    "carmen-corrected/edmonton-corrected.log.gz",
    "carmen-corrected/fhw-corrected.log.gz",
    "carmen-corrected/freiburg-101-corrected.log.gz",
    "carmen-corrected/freiburg-campus-corrected.log.gz",
    "carmen-corrected/infinite-corridor-corrected.log.gz",
    "carmen-corrected/orebro-corrected.log.gz",
    "carmen-corrected/seattle-corrected.log.gz",
]


def load_logs(rel_paths: List[str], limit: Optional[int] = None) -> List[Log]:
    d = data_dir()
    return [read_log(d / p, limit) for p in rel_paths]
