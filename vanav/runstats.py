"""What a backend reports of its run, typed: the counts, choices and costs beside the estimate.

Every backend fills one of these (:class:`MekfStats`, :class:`FixedLagStats`,
:class:`BatchStats`, all :class:`RunStats`) into :attr:`vanav.Trajectory.stats`, and the command
line, comparisons and sweeps read their fields. Per-sensor normalised innovations travel beside
them as :class:`NisSeries` in :attr:`vanav.Trajectory.nis`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import math
from collections import deque

import numpy as np

from vanav.stats import chi2_ppf

__all__ = ["StreamCounts", "NisSeries", "NisLog", "DvlCalibration", "RunStats", "MekfStats", "SmootherStats", "FixedLagStats",
           "BatchStats"]


@dataclass
class StreamCounts:
    """One aiding stream's rows: how many there were and how many each acceptance rule rejected
    (DVL bottom lock, speed and altitude; Algorithm 1's tag count and distance)."""

    total: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    beam_pings: int = 0  # DVL pings some beams lost, used beam by beam
    beams_used: int = 0


@dataclass
class NisSeries:
    """One sensor's normalised innovations (MEKF) or whitened squared residuals (smoothers):
    the time of each, its value, whether it was used (not gated) and the measurement's dimension
    (the chi-square degrees of freedom it should follow)."""

    t: np.ndarray
    value: np.ndarray
    accepted: np.ndarray
    dim: int


class NisLog:
    """A streaming filter's normalised innovations, in bounded memory: running statistics per
    sensor (count, mean, share inside the two-sided 95 % chi-square band, gated) over the whole
    run, the newest ``window`` entries ``(t, sensor, nis, accepted)``, and every entry only when
    ``keep_all`` (a filter on a vessel runs for days)."""

    def __init__(self, window: int = 1000, keep_all: bool = False):
        self.recent: deque = deque(maxlen=int(window))
        self.all: list | None = [] if keep_all else None
        self._stats: dict[str, list] = {}  # sensor -> [n, sum of nis, in band, gated]
        self._n = 0

    def add(self, t: float, sensor: str, nis: float, accepted: bool, dim: int) -> None:
        entry = (t, sensor, nis, accepted)
        self.recent.append(entry)
        if self.all is not None:
            self.all.append(entry)
        s = self._stats.setdefault(sensor, [0, 0.0, 0, 0, int(dim)])
        if accepted:
            lo, hi = _band(int(dim))
            s[0] += 1
            s[1] += nis
            s[2] += lo <= nis <= hi
        else:
            s[3] += 1
        self._n += 1

    def __len__(self) -> int:
        return self._n

    def summary(self) -> dict[str, tuple[float, float, int, int]]:
        """Per sensor: ``(mean NIS of the used measurements, share in the 95 % band, used, gated)``."""
        return {k: (s[1] / s[0] if s[0] else math.nan, s[2] / s[0] if s[0] else math.nan, s[0], s[3])
                for k, s in sorted(self._stats.items())}

    def state(self) -> tuple:
        """What :meth:`restore` needs to undo what was added since (a rollback of late aids)."""
        return self._n, {k: list(v) for k, v in self._stats.items()}

    def restore(self, state: tuple) -> None:
        n, stats = state
        drop = self._n - n
        for _ in range(min(drop, len(self.recent))):
            self.recent.pop()
        if self.all is not None:
            del self.all[n:]
        self._n, self._stats = n, {k: list(v) for k, v in stats.items()}


_BANDS: dict[int, tuple[float, float]] = {}


def _band(dim: int) -> tuple[float, float]:
    if dim not in _BANDS:
        _BANDS[dim] = (chi2_ppf(0.025, dim), chi2_ppf(0.975, dim))
    return _BANDS[dim]


@dataclass
class DvlCalibration:
    """The DVL's residual scale factors and misalignment as the smoothers estimate them, 1-sigma beside."""

    scale: list[float]
    scale_sigma: list[float]
    misalignment_deg: list[float]
    misalignment_sigma_deg: list[float]

    @classmethod
    def from_estimate(cls, cal: np.ndarray, cov: np.ndarray | None) -> "DvlCalibration":
        """From the 6-vector ``[scale (3), misalignment (3) rad]`` and its covariance (None: unknown)."""
        sd = np.full(6, np.nan) if cov is None else np.sqrt(np.diag(cov))
        return cls(cal[0:3].tolist(), sd[0:3].tolist(), np.degrees(cal[3:6]).tolist(), np.degrees(sd[3:6]).tolist())


@dataclass
class RunStats:
    """What every backend reports.

    ``streams``: acceptance counts per aiding stream (``dvl``, ``tags``, ``gnss``, ``position``);
    ``input_faults``: the rows the input lost before estimation (non-finite, impossible), as lines;
    ``restarts``: the IMU gaps longer than ``[imu] max_gap_s`` that the estimate restarted after;
    ``invalid_rows``: rows whose estimate is not a number (labelled ``invalid``);
    ``updates`` and ``gated``: measurements used and rejected by a chi-square gate, per sensor
    (``dvl``, ``tag_position``, ``tag_heading``, ``gravity``, ``gnss``, ``position``).
    """

    backend: str = ""
    initialised_from: str = ""
    imu_samples: int = 0
    imu_gaps_bridged: int = 0
    run_time_s: float = 0.0
    streams: dict[str, StreamCounts] = field(default_factory=dict)
    updates: dict[str, int] = field(default_factory=dict)
    gated: dict[str, int] = field(default_factory=dict)
    input_faults: list[str] = field(default_factory=list)  # rows dropped from the input, one line per file and reason
    restarts: list[str] = field(default_factory=list)  # IMU gaps the estimate restarted after, one line each
    invalid_rows: int = 0  # rows whose estimate is not a number (mode "invalid")

    def absorb(self, other: "RunStats") -> None:
        """Add the counts of a later stretch of the same mission (a run restarted after an IMU gap)."""
        self.imu_samples += other.imu_samples
        self.imu_gaps_bridged += other.imu_gaps_bridged
        self.run_time_s += other.run_time_s
        self.invalid_rows += other.invalid_rows
        for name, c in other.streams.items():
            mine = self.streams.setdefault(name, StreamCounts(0, {}))
            mine.total += c.total
            for k, v in c.rejected.items():
                mine.rejected[k] = mine.rejected.get(k, 0) + v
            mine.beam_pings += c.beam_pings
            mine.beams_used += c.beams_used
        for table, more in ((self.updates, other.updates), (self.gated, other.gated)):
            for k, v in more.items():
                table[k] = table.get(k, 0) + v
        self.restarts.extend(other.restarts)
        for name in ("dead_reckoning_holds", "covariance_resets", "covariance_repairs", "beams_unused", "keyframes", "robust_downweighted",
                     "smoother_restarts", "too_late", "relinearized", "marginal_failures", "iterations", "qr_steps",
                     "unevaluated_measurements"):
            if hasattr(self, name) and hasattr(other, name):
                setattr(self, name, getattr(self, name) + getattr(other, name))
        if hasattr(self, "converged") and hasattr(other, "converged"):
            self.converged = self.converged and other.converged
        for name in ("restart_reasons", "solver_failures"):
            if hasattr(self, name) and hasattr(other, name):
                getattr(self, name).extend(getattr(other, name))

    def rejections(self) -> dict[str, dict[str, int]]:
        """Measurements not used, per stream: ``total`` and the count per acceptance rule, plus
        ``gated`` where a chi-square gate rejected some."""
        out = {s: {"total": int(c.total), **{k: int(v) for k, v in c.rejected.items()},
                   **({"beam_pings": c.beam_pings, "beams_used": c.beams_used} if c.beam_pings else {})}
               for s, c in self.streams.items()}
        for sensor, n in self.gated.items():
            stream = "tags" if sensor.startswith("tag") else sensor
            if stream in out and n:
                out[stream]["gated"] = out[stream].get("gated", 0) + int(n)
        return out

    def summary(self, t: np.ndarray, mode: np.ndarray) -> str:
        """A few lines for the command line: speed, acceptance, gates, modes and the backend's own."""
        span = float(t[-1] - t[0]) if len(t) else 0.0
        lines = [f"{self.backend}: {self.imu_samples} IMU samples in {self.run_time_s:.2f} s "
                 f"({span / max(self.run_time_s, 1e-9):.0f}x real time), initialised from {self.initialised_from}"]
        lines.extend(f"  input: {f}" for f in self.input_faults)
        lines.extend(f"  restart: {r}" for r in self.restarts)
        if self.invalid_rows:
            lines.append(f"  INVALID: {self.invalid_rows} rows without a finite estimate (mode invalid)")
        for sensor, c in self.streams.items():
            rej = ", ".join(f"{k} {v}" for k, v in c.rejected.items() if v)
            lines.append(f"  {sensor:8s} {c.total} samples" + (f"; rejected: {rej}" if rej else "; none rejected")
                         + (f"; {c.beam_pings} partial-lock pings given as {c.beams_used} beams" if c.beam_pings else ""))
        lines.extend(self._gate_lines())
        modes, counts = np.unique(mode, return_counts=True)
        lines.append("  modes: " + ", ".join(f"{m} {100 * c / len(mode):.0f}%" for m, c in zip(modes, counts)))
        lines.extend(self._backend_lines())
        return "\n".join(lines)

    def _gate_lines(self) -> list[str]:
        return []

    def _backend_lines(self) -> list[str]:
        return []


@dataclass
class MekfStats(RunStats):
    """The MEKF's: aids held for dead reckoning, covariance resets (the paper's recovery) and repairs."""

    dead_reckoning_holds: int = 0
    covariance_resets: int = 0
    covariance_repairs: int = 0
    beams_unused: int = 0  # beams of pings with fewer than three, in dead reckoning (no velocity to hold)
    gates_set: tuple = ()  # the sensors a [mekf] gates entry gates

    def _gate_lines(self) -> list[str]:
        gated = {k: v for k, v in self.gated.items() if v}
        if not gated and not self.gates_set:
            return ["  chi-square gate: none set ([mekf] gates)"]
        return ["  chi-square gate: " + (", ".join(f"{k} {v}" for k, v in gated.items()) if gated else "nothing rejected")]

    def _backend_lines(self) -> list[str]:
        out = [f"  covariance resets {self.covariance_resets}, repairs {self.covariance_repairs}, "
               f"IMU gaps bridged {self.imu_gaps_bridged}"]
        if self.beams_unused:
            out.append(f"  DVL beams not used: {self.beams_unused} (dead reckoning holds a velocity of three or more)")
        return out


@dataclass
class SmootherStats(RunStats):
    """What both smoothers report: keyframes, the DVL calibration (when estimated), time per part."""

    keyframes: int = 0
    robust_downweighted: int = 0
    dvl_calibration: DvlCalibration | None = None
    clock_offsets: dict = field(default_factory=dict)  # sensor -> (offset [s], 1-sigma [s]) when estimated
    camera_extrinsics: dict = field(default_factory=dict)  # camera -> rotation/translation corrections with 1-sigma
    dvl_lever_arm: dict = field(default_factory=dict)  # the estimated lever arm, its correction and 1-sigma [m]
    timings_s: dict[str, float] = field(default_factory=dict)

    def _details(self) -> str:
        return ""

    def _backend_lines(self) -> list[str]:
        lines = [f"  {self.keyframes} keyframes{self._details()}; IMU gaps bridged {self.imu_gaps_bridged}"]
        lines.extend(self._more_lines())
        c = self.dvl_calibration
        if c is not None:
            lines.append("  DVL calibration: scale " + ", ".join(f"{100 * v:+.2f}%" for v in c.scale)
                         + "; misalignment " + ", ".join(f"{v:+.3f}" for v in c.misalignment_deg) + " deg")
        if self.clock_offsets:
            lines.append("  clock offsets (stamps late by): " + ", ".join(
                f"{k} {1e3 * v:+.1f} +- {1e3 * sd:.1f} ms" for k, (v, sd) in self.clock_offsets.items()))
        for name, e in self.camera_extrinsics.items():
            lines.append(f"  camera {name} extrinsics: rotation " + ", ".join(
                f"{v:+.3f}" for v in e["rotation_deg"]) + " deg (+- " + ", ".join(f"{v:.3f}" for v in e["rotation_sigma_deg"])
                + "), translation " + ", ".join(f"{100 * v:+.1f}" for v in e["translation_m"]) + " cm (+- "
                + ", ".join(f"{100 * v:.1f}" for v in e["translation_sigma_m"]) + ")")
        if self.dvl_lever_arm:
            la = self.dvl_lever_arm
            lines.append("  DVL lever arm: " + ", ".join(f"{100 * v:+.1f}" for v in la["lever_arm_m"]) + " cm (+- "
                         + ", ".join(f"{100 * v:.1f}" for v in la["sigma_m"]) + ")")
        return lines

    def _more_lines(self) -> list[str]:
        return []


@dataclass
class FixedLagStats(SmootherStats):
    """The fixed-lag smoother's: its window, restarts (with reasons), measurements that arrived
    after their keyframe left the window, relinearisations, marginals that could not be had."""

    lag_s: float = 0.0
    smoother_restarts: int = 0
    restart_reasons: list[str] = field(default_factory=list)
    too_late: int = 0
    relinearized: int = 0
    marginal_failures: int = 0
    keyframes_skipped: int = 0  # online: grid points that made no keyframe while the smoother was behind

    def _details(self) -> str:
        skipped = f", keyframes skipped {self.keyframes_skipped}" if self.keyframes_skipped else ""
        return (f", lag {self.lag_s:g} s, smoother restarts {self.smoother_restarts}, relinearised {self.relinearized}, "
                f"too late {self.too_late}{skipped}")

    def _more_lines(self) -> list[str]:
        return [f"    restart: {reason}" for reason in self.restart_reasons[:3]]


@dataclass
class BatchStats(SmootherStats):
    """The batch smoother's: iterations and whether they converged, costs, solver fall-backs."""

    iterations: int = 0
    converged: bool = False
    initial_cost: float = float("nan")
    final_cost: float = float("nan")
    unevaluated_measurements: int = 0
    qr_steps: int = 0
    solver_failures: list[str] = field(default_factory=list)
    marginals_by_qr: bool = False

    def _details(self) -> str:
        return f", {self.iterations} iterations ({'converged' if self.converged else 'NOT converged'})"
