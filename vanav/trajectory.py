"""The one trajectory format every backend writes: ``trajectory.csv`` and ``trajectory.tum``.

``trajectory.csv`` columns (the format every backend and outside tool relies on)::

    t,n,e,d,vn,ve,vd,qw,qx,qy,qz,roll,pitch,yaw,bax,bay,baz,bgx,bgy,bgz,
    sn,se,sd,svn,sve,svd,sroll,spitch,syaw,mode[,cov_n_n,...,cov_rz_rz],hpl95_m,trust_s,alert

(the 1-sigma columns: NED position and velocity, body-frame attitude error), ``mode`` the
aiding of that instant, then (when the backend has it) the 21 upper-triangle entries of the 6x6
covariance of ``[dp_n, dtheta]``, so that a saved trajectory is evaluated exactly as in the run,
and last the integrity columns (:mod:`vanav.integrity`): ``hpl95_m``, the horizontal
protection level at 95 % (derived from the covariance, recomputed on reading), ``trust_s``, the
predicted time until it would exceed ``[integrity] limit_m`` without an absolute aid (``inf``:
not within ``horizon_s``; empty where the run did not predict it), and ``alert`` (1 while
``hpl95_m`` exceeds the limit or is unknown, else 0; empty likewise). ``trajectory.tum``: ``t x y z qx qy qz qw`` with NED positions, on
the dataset's original clock (``t0_ns``) so that evo can read it beside other tools' output.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from itertools import chain
from pathlib import Path

import numpy as np

from vanav.errors import DataWarning, InputError
from vanav.geometry import quat_to_euler
from vanav.integrity import hpl95
from vanav.io.atomic import atomic_write
from vanav.io.outputs import claim_output_dir, record_outputs
from vanav.streams import QUAT_NORM_TOL, TRAJECTORY_COLUMNS as CSV_COLUMNS, TRAJECTORY_COV_COLUMNS as COV_COLUMNS
from vanav.runstats import NisSeries, RunStats

__all__ = ["Trajectory", "CovarianceStack", "CSV_COLUMNS", "load_trajectory", "write_tum"]


_CHUNK = 20_000  # rows formatted at a time when writing
INTEGRITY_COLUMNS = ("hpl95_m", "trust_s", "alert")
# numbers as text: "%r" of a float is its repr (the shortest text that reads back to the same
# float); one format per row, applied by the interpreter's own formatting, not per cell
_TUM_ROW = "%.9f" + " %r" * 7 + "\n"


def write_tum(path: str | os.PathLike, t: np.ndarray, p: np.ndarray, q: np.ndarray, t0_ns: int = 0) -> Path:
    """Poses in TUM format (``t x y z qx qy qz qw``, NED positions, absolute seconds), atomically."""
    path = Path(path)
    t_abs = np.asarray(t) + t0_ns * 1e-9
    q = np.asarray(q, dtype=float)
    p = np.asarray(p, dtype=float)
    with atomic_write(path, "w", encoding="utf-8", newline="\n") as fh:
        for a in range(0, t_abs.size, _CHUNK):
            qa = q[a:a + _CHUNK] / np.linalg.norm(q[a:a + _CHUNK], axis=1, keepdims=True)
            rows = np.column_stack([t_abs[a:a + _CHUNK], p[a:a + _CHUNK], qa[:, 1:4], qa[:, 0]]).tolist()
            fh.writelines(_TUM_ROW % tuple(r) for r in rows)
    return path



class CovarianceStack:
    """The symmetric 6x6 covariances of ``[dp_n, dtheta]`` of a trajectory's rows, kept as their
    upper triangles (21 numbers a row, row by row: 58 % of the memory of full matrices). Indexing
    gives full matrices: ``stack[k]`` is 6x6, ``stack[rows]`` is ``(len(rows), 6, 6)``."""

    __slots__ = ("packed",)
    _IU = np.triu_indices(6)

    def __init__(self, packed: np.ndarray):
        self.packed = np.asarray(packed, dtype=float).reshape(-1, 21)

    @classmethod
    def of(cls, cov) -> "CovarianceStack | None":
        """A stack of ``cov``: full ``(n, 6, 6)`` matrices, packed ``(n, 21)`` rows or a stack."""
        if cov is None or isinstance(cov, CovarianceStack):
            return cov
        cov = np.asarray(cov, dtype=float)
        return cls(cov[:, cls._IU[0], cls._IU[1]] if cov.ndim == 3 else cov)

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.packed.shape[0], 6, 6)

    def __len__(self) -> int:
        return self.packed.shape[0]

    def __getitem__(self, idx) -> np.ndarray:
        p = self.packed[idx]
        out = np.zeros(p.shape[:-1] + (6, 6))
        out[..., self._IU[0], self._IU[1]] = p
        return out + np.swapaxes(np.triu(out, 1), -1, -2)

    def rows(self, idx) -> "CovarianceStack":
        """The stack of some rows (a slice, a mask or indices)."""
        return CovarianceStack(self.packed[idx])


@dataclass
class Trajectory:
    """An estimate over time. ``x`` rows are ``[p, v, b_acc, q, b_gyro]`` (Algorithm 2 order),
    ``sigma`` rows the nine 1-sigma columns, ``mode`` one label per row, ``cov_pa`` (optional)
    the 6x6 covariance of ``[dp_n, dtheta]`` per row for NEES (a :class:`CovarianceStack`; full
    ``(n, 6, 6)`` matrices given are packed); ``stats`` what the backend reports
    of its run, ``nis`` its normalised innovations per sensor."""

    t: np.ndarray
    x: np.ndarray
    sigma: np.ndarray
    mode: np.ndarray
    backend: str = ""
    cov_pa: CovarianceStack | None = None
    t0_ns: int = 0
    stats: RunStats = field(default_factory=RunStats)
    nis: dict[str, NisSeries] = field(default_factory=dict)  # per sensor
    variants: dict = field(default_factory=dict)  # other estimates of the same run, e.g. "smoothed"
    #: per row ``[var(beta), cov(psi, beta), cov(p_n, beta), cov(p_e, beta), since_abs_s]`` (the
    #: heading-rate bias ``beta``; :func:`vanav.integrity.trust_time`) when the backend has them
    heading_bias: np.ndarray | None = None
    #: ``(trust_s, alert, limit_m)`` once predicted (:meth:`predict_integrity`; read back from a file)
    integrity: tuple | None = None
    #: ``(DriftModel, IntegrityConfig)`` a run attaches: :meth:`trust` predicts from it when asked
    integrity_model: tuple | None = None

    def __post_init__(self):
        self.cov_pa = CovarianceStack.of(self.cov_pa)

    p = property(lambda self: self.x[:, 0:3])
    v = property(lambda self: self.x[:, 3:6])
    b_acc = property(lambda self: self.x[:, 6:9])
    q = property(lambda self: self.x[:, 9:13])
    b_gyro = property(lambda self: self.x[:, 13:16])

    def __len__(self) -> int:
        return self.t.size

    def horizontal_cov(self, rows=slice(None)) -> np.ndarray:
        """The 2x2 covariance of the north and east position error at some rows (from the 6x6
        covariance, else the 1-sigma columns)."""
        if self.cov_pa is not None:
            packed = self.cov_pa.packed[rows]
            C = np.empty(packed.shape[:-1] + (2, 2))
            C[..., 0, 0], C[..., 0, 1], C[..., 1, 1] = packed[..., 0], packed[..., 1], packed[..., 6]
            C[..., 1, 0] = C[..., 0, 1]
            return C
        s = self.sigma[rows]
        C = np.zeros(s.shape[:-1] + (2, 2))
        C[..., 0, 0], C[..., 1, 1] = s[..., 0] ** 2, s[..., 1] ** 2
        return C

    @property
    def hpl95(self) -> np.ndarray:
        """``hpl95_m`` per row: the radius the horizontal error stays inside with 95 % probability
        by the estimate's covariance (:func:`vanav.integrity.hpl95`)."""
        return hpl95(self.horizontal_cov())

    def trust(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(trust_s, alert)`` per row: as read or predicted, else predicted now from the model
        the run attached (None without either)."""
        if self.integrity is None and self.integrity_model is not None:
            self.predict_integrity(*self.integrity_model)
        return None if self.integrity is None else self.integrity[:2]

    def predict_integrity(self, model, config, nis_absolute=None, plan=None) -> tuple[np.ndarray, np.ndarray]:
        """``trust_s`` and ``alert`` per row from a :class:`~vanav.integrity.DriftModel` and an
        :class:`~vanav.integrity.IntegrityConfig` (kept in :attr:`integrity`, written by
        :meth:`save`). Without the backend's heading-bias covariances, the model's
        steady-state bias variance stands in; the time since the last absolute aid then comes
        from the accepted innovations of ``nis_absolute`` (sensor names; default
        :data:`vanav.measurements.ABSOLUTE_SENSORS`). With a :class:`~vanav.integrity.Plan` the
        trust time is predicted along the planned motion
        (:func:`~vanav.integrity.trust_time_along`), else at each row's present velocity."""
        from vanav.geometry import quat_to_rot
        from vanav.integrity import consider_terms, trust_time, trust_time_along

        n = len(self)
        C_h = self.horizontal_cov()
        R = quat_to_rot(self.q)
        hd = np.full((n, 7), np.nan)
        if self.cov_pa is not None:
            P = self.cov_pa[slice(None)]
            u = R[:, 2, :]  # the heading error is u . dtheta
            hd[:, 0] = np.einsum("ni,nij,nj->n", u, P[:, 3:, 3:], u)
            hd[:, 3:5] = np.einsum("nij,nj->ni", P[:, 0:2, 3:], u)
        else:
            hd[:, 0], hd[:, 3:5] = self.sigma[:, 8] ** 2, 0.0
        rate = None
        if self.heading_bias is not None:
            hb = self.heading_bias
            hd[:, 1], hd[:, 2], hd[:, 5:7] = hb[:, 0], hb[:, 1], hb[:, 2:4]
            since, rate = hb[:, 4], hb[:, 5:8]
        else:
            from vanav.measurements import ABSOLUTE_SENSORS

            names = ABSOLUTE_SENSORS if nis_absolute is None else nis_absolute
            ta = [s.t[s.accepted] for k, s in self.nis.items() if k in names]
            ta = np.sort(np.concatenate(ta)) if ta else np.empty(0)
            j = np.searchsorted(ta, self.t, side="right") - 1
            last = ta[np.maximum(j, 0)] if ta.size else np.full(n, np.nan)
            since = np.where(j >= 0, self.t - last, self.t - (self.t[0] if n else 0.0))
        trust = np.empty(n)
        if plan is not None:
            if self.heading_bias is not None and self.heading_bias.shape[1] >= 20:
                D, M = self.heading_bias[:, 8:14].reshape(n, 2, 3), self.heading_bias[:, 14:20].reshape(n, 2, 3)
            else:  # a straight path at the present velocity since the last absolute aid
                vb = np.einsum("nji,nj->ni", R, self.v)
                tau = np.nan_to_num(np.asarray(since, dtype=float), nan=0.0)[:, None, None]
                D = tau * R[:, 0:2, :] * vb[:, None, :]
                M = tau * np.cross(R[:, 0:2, :], vb[:, None, :])  # the rows of R S(v_b) are r_i x v_b
            trust[:] = trust_time_along(plan, self.t, C_h, R, hd, D, M, model, config.limit_m, config.horizon_s)
        else:
            for a in range(0, n, _CHUNK):  # a block at a time: a long mission's temporaries stay small
                sl = slice(a, a + _CHUNK)
                K1, K2 = consider_terms(R[sl], self.v[sl], model, since[sl], None if rate is None else rate[sl])
                trust[sl] = trust_time(C_h[sl], self.v[sl, 0:2], hd[sl], K1, K2, model, config.limit_m, config.horizon_s)
        hpl = self.hpl95
        alert = ~(hpl <= config.limit_m)  # an unknown bound (no covariance) is no bound: the alert too
        self.integrity = (trust, alert, float(config.limit_m))
        return trust, alert

    @property
    def rpy(self) -> np.ndarray:
        return quat_to_euler(self.q)

    def as_table(self):
        """The estimate as a table of the ``truth`` stream's columns (to serve as a reference), with
        its covariance (``cov_*``) when it has one -- as its Odometry carries it, so that a
        trajectory and its Odometry are the same reference; rows without a finite estimate are
        left out."""
        from vanav.streams import Table

        ok = np.asarray(self.mode) != "invalid"
        cols = ("t", "n", "e", "d", "vn", "ve", "vd", "qw", "qx", "qy", "qz")
        data = np.column_stack([self.t, self.p, self.v, self.q])
        if self.cov_pa is not None:
            cols, data = cols + COV_COLUMNS, np.column_stack([data, self.cov_pa.packed])
        return Table(cols, data[ok])

    @classmethod
    def concatenate(cls, parts: list["Trajectory"]) -> "Trajectory":
        """One trajectory of consecutive stretches of the same mission, in time order; the stats
        of the first absorb the others', the NIS series and the variants join likewise."""
        if len(parts) == 1:
            return parts[0]
        first = parts[0]
        cov = None if any(p.cov_pa is None for p in parts) else CovarianceStack(np.concatenate([p.cov_pa.packed for p in parts]))
        nis = {}
        for name in sorted({k for p in parts for k in p.nis}):
            series = [p.nis[name] for p in parts if name in p.nis]
            nis[name] = NisSeries(np.concatenate([s.t for s in series]), np.concatenate([s.value for s in series]),
                                  np.concatenate([s.accepted for s in series]), series[0].dim)
        stats = first.stats
        for p in parts[1:]:
            if p.stats is not stats:
                stats.absorb(p.stats)
        variants = {}
        for k in first.variants:
            if all(k in p.variants for p in parts):
                for p in parts[1:]:  # a variant shares its run's statistics: absorbed once, above
                    if p.variants[k].stats is p.stats:
                        p.variants[k].stats = stats
                variants[k] = cls.concatenate([p.variants[k] for p in parts])
        return cls(np.concatenate([p.t for p in parts]), np.concatenate([p.x for p in parts]),
                   np.concatenate([p.sigma for p in parts]), np.concatenate([np.asarray(p.mode, dtype=object) for p in parts]).astype(str),
                   first.backend, cov, first.t0_ns, stats, nis, variants,
                   heading_bias=None if any(p.heading_bias is None for p in parts)
                   else np.concatenate([p.heading_bias for p in parts]))

    def rows(self, idx) -> "Trajectory":
        """The trajectory of some rows (a slice, a mask or indices), with the same statistics."""
        integ = None if self.integrity is None else (self.integrity[0][idx], self.integrity[1][idx], self.integrity[2])
        return Trajectory(self.t[idx], self.x[idx], self.sigma[idx], np.asarray(self.mode)[idx], self.backend,
                          None if self.cov_pa is None else self.cov_pa.rows(idx), self.t0_ns, self.stats, self.nis,
                          heading_bias=None if self.heading_bias is None else self.heading_bias[idx], integrity=integ,
                          integrity_model=self.integrity_model)

    def every(self, stride: int) -> "Trajectory":
        return self.rows(slice(0, None, stride))

    def save(self, folder: str | os.PathLike) -> tuple[Path, Path]:
        """Write ``trajectory.csv`` and ``trajectory.tum`` into ``folder`` (atomically; either
        replaced only when vanav wrote it, see :mod:`vanav.io.outputs`)."""
        folder = claim_output_dir(folder, ("trajectory.csv", "trajectory.tum"))
        self.trust()  # before anything is written: a failure leaves nothing behind
        folder.mkdir(parents=True, exist_ok=True)
        csv_path, tum_path = folder / "trajectory.csv", folder / "trajectory.tum"
        # the TUM file has no mode column: rows without a finite estimate stay out of it; it is
        # written first, the csv that readers open last, so an interrupted save looks incomplete
        ok = np.asarray(self.mode) != "invalid"
        write_tum(tum_path, self.t[ok], self.p[ok], self.q[ok], self.t0_ns)
        cov = self.cov_pa
        with atomic_write(csv_path, "w", encoding="utf-8", newline="\n") as fh:
            fh.write(",".join(CSV_COLUMNS + (COV_COLUMNS if cov is not None else ()) + INTEGRITY_COLUMNS) + "\n")
            n_num = len(CSV_COLUMNS) - 1  # every column but the mode
            fmt = ",".join(["%r"] * n_num) + ",%s" + (",%.10g" * 21 if cov is not None else "")
            fmt += ",%.6g,,\n" if self.integrity is None else ",%.6g,%.6g,%d\n"
            for a in range(0, len(self), _CHUNK):  # a block at a time: text of every row at once is ~60 B a cell
                sl = slice(a, a + _CHUNK)
                num = np.column_stack([self.t[sl], self.p[sl], self.v[sl], self.q[sl], quat_to_euler(self.q[sl]),
                                       self.b_acc[sl], self.b_gyro[sl], self.sigma[sl]]).tolist()
                cols = [num, [[m] for m in np.asarray(self.mode[sl]).tolist()]]
                if cov is not None:  # covariances to 10 significant digits (a NEES to ~1e-9 relative)
                    cols.append(cov.packed[sl].tolist())
                cols.append([[h] for h in hpl95(self.horizontal_cov(sl)).tolist()])
                if self.integrity is not None:
                    cols.append([[tr, int(bool(al))] for tr, al in zip(np.asarray(self.integrity[0][sl]).tolist(),
                                                                        np.asarray(self.integrity[1][sl]).tolist())])
                fh.writelines(fmt % tuple(chain.from_iterable(parts)) for parts in zip(*cols))
        record_outputs(folder, ("trajectory.csv", "trajectory.tum"))
        return csv_path, tum_path


def load_trajectory(path: str | os.PathLike, backend: str = "") -> Trajectory:
    """Read a ``trajectory.csv`` (or the folder that holds one)."""
    path = Path(path)
    if path.is_dir():
        path = path / "trajectory.csv"
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise InputError(f"{path}: missing file") from None
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not a UTF-8 text file ({exc.reason} at byte {exc.start})") from None
    except OSError as exc:  # a directory, a symbolic-link loop, no permission
        raise InputError(f"{path}: cannot be read ({exc.strerror or type(exc).__name__})") from None
    if not lines:
        raise InputError(f"{path}: empty file")
    header = lines[0].split(",")
    missing = [c for c in CSV_COLUMNS if c not in header]
    if missing:
        raise InputError(f"{path}: missing column '{missing[0]}' (not a vanav trajectory.csv)")
    idx = [header.index(c) for c in CSV_COLUMNS]
    rows = [ln.split(",") for ln in lines[1:] if ln.strip()]
    if not rows:
        raise InputError(f"{path}: no data rows")
    for k, r in enumerate(rows, start=2):
        if len(r) != len(header):
            raise InputError(f"{path}: line {k}: {len(r)} fields, but the header has {len(header)}")
    table = np.array(rows, dtype=str)  # every cell, once: the columns below are taken from it
    arr = table[:, idx]
    try:
        num = arr[:, :-1].astype(float)
    except ValueError:
        for k, r in enumerate(arr, start=2):
            for j, c in enumerate(r[:-1]):
                try:
                    float(c)
                except ValueError:
                    raise InputError(f"{path}: line {k}, column '{CSV_COLUMNS[j]}': {str(c)!r} is not a number") from None
        raise
    if np.any(np.diff(num[:, 0]) <= 0):
        k = int(np.flatnonzero(np.diff(num[:, 0]) <= 0)[0]) + 3
        raise InputError(f"{path}: line {k}, column 't': timestamps must increase")
    x = np.column_stack([num[:, 1:7], num[:, 14:17], num[:, 7:11], num[:, 17:20]])  # [p, v, b_acc, q, b_gyro]
    cov = None
    present = [c for c in COV_COLUMNS if c in header]
    if len(present) == len(COV_COLUMNS):
        cells = table[:, [header.index(c) for c in COV_COLUMNS]]
        try:
            cov = cells.astype(float)
        except ValueError:
            raise InputError(f"{path}: a covariance column (cov_*) holds something that is not a number") from None
    elif present:
        missing = next(c for c in COV_COLUMNS if c not in header)
        warnings.warn(f"{path}: column '{missing}' missing of the covariance columns cov_n_n..cov_rz_rz: the covariance "
                      "is not read (NEES from the 1-sigma columns)", DataWarning, stacklevel=2)
    integrity = None
    if ("trust_s" in header) != ("alert" in header):
        warnings.warn(f"{path}: one of the columns 'trust_s', 'alert' without the other: the integrity is not read",
                      DataWarning, stacklevel=2)
    elif "trust_s" in header:
        cells = table[:, [header.index("trust_s"), header.index("alert")]]
        empty = cells == ""
        if np.all(empty):
            pass  # written without a prediction
        elif np.any(empty):
            k = int(np.flatnonzero(empty.any(axis=1))[0]) + 2
            warnings.warn(f"{path}: line {k}: an empty 'trust_s' or 'alert' where other rows have them: the integrity "
                          "is not read", DataWarning, stacklevel=2)
        else:
            vals = np.full(cells.shape, np.nan)
            for j, col in enumerate(("trust_s", "alert")):
                for k, c in enumerate(cells[:, j]):
                    try:
                        vals[k, j] = float(c)
                    except ValueError:
                        raise InputError(f"{path}: line {k + 2}, column '{col}': {str(c)!r} is not a number") from None
            trust, alert = vals[:, 0], vals[:, 1]
            bad = np.flatnonzero(~((alert == 0) | (alert == 1)))
            if bad.size:
                raise InputError(f"{path}: line {int(bad[0]) + 2}, column 'alert': {str(cells[bad[0], 1])!r} is not 0 or 1")
            bad = np.flatnonzero(trust < 0)
            if bad.size:
                raise InputError(f"{path}: line {int(bad[0]) + 2}, column 'trust_s': {str(cells[bad[0], 0])!r} is negative")
            integrity = (trust, alert == 1, float("nan"))
    mode = arr[:, -1].copy()
    qn = np.linalg.norm(x[:, 9:13], axis=1)
    bad = (mode != "invalid") & ~(np.abs(qn - 1.0) <= QUAT_NORM_TOL)
    if np.any(bad):  # not a rotation: the row holds no estimate
        lines = (np.flatnonzero(bad) + 2).tolist()
        warnings.warn(f"{path}: {len(lines)} row(s) with a quaternion norm off 1 by more than {QUAT_NORM_TOL} (line "
                      f"{', '.join(map(str, lines[:5]))}{'...' if len(lines) > 5 else ''}): marked invalid", DataWarning,
                      stacklevel=2)
        mode[bad] = "invalid"
        x[bad] = np.nan
    return Trajectory(num[:, 0], x, num[:, 20:29], mode, backend or path.parent.name, cov_pa=cov, integrity=integrity)
