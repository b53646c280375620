"""The full-batch smoother: the whole mission as one factor graph, solved after the mission.

Each iteration, GTSAM linearises the IMU factors and priors (C++), the measurement factors are
linearised in one compiled pass at their true times (:mod:`vanav.graph._kernels`), both go into
one Gaussian factor graph, and GTSAM eliminates it (multifrontal Cholesky, COLAMD ordering) for
the step, which is retracted on the manifold. Levenberg-Marquardt damping is added only when a
Gauss-Newton step fails to lower the cost; ``optimizer = "gauss-newton"`` never damps.
Marginal covariances of every keyframe come from the final linearisation (:class:`gtsam.Marginals`).

Linearising the measurement factors in Python-free code and handing GTSAM plain Jacobian
factors is what makes the batch fast: a Python ``CustomFactor`` would be called from inside the
optimiser once per factor and iteration, with a copy of the values each time.
"""

from __future__ import annotations

import time
import warnings

import gtsam
import numpy as np
from tqdm import tqdm
from gtsam.symbol_shorthand import B, V, X

from vanav.dataset import Dataset
from vanav.errors import DataWarning
from vanav.runstats import BatchStats, DvlCalibration
from vanav.trajectory import Trajectory

from vanav.graph import _kernels as kern
from vanav.graph.config import GraphConfig
from vanav.graph.gtsam_shims import C, insert_bias, insert_state, states_from_values, to_bias
from vanav.graph.outputs import keyframe_trajectory, nis_by_sensor
from vanav.graph.problem import Problem, build_problem, priors

__all__ = ["run_batch", "optimise", "marginals", "measurement_factors", "imu_graph"]


def measurement_factors(prob: Problem, A, b, dim, meas=None, split: bool = False) -> list:
    """Whitened :class:`gtsam.JacobianFactor` s, one per keyframe with measurements, rows stacked.

    Keys ``X(k), V(k), B(k)``; with the DVL calibration estimated, ``X(k), V(k), C`` instead (a
    Jacobian factor takes at most three keys here), the bias columns then left out: biases enter
    a measurement only through the <= 0.1 s propagation from its keyframe (``db_a t^2/2``,
    micrometres) and the DVL's lever-arm rate (``|l| db_g``, 1e-5 m/s against a 1-cm/s noise),
    while the IMU factors carry all that is known of them; the residual itself is always
    evaluated with the current biases. ``split``: DVL rows on ``X, V, C`` and the others on
    ``X, V, B`` (keeps the calibration key out of the tag factors; the fixed-lag smoother's
    updates are faster so).
    """
    m = prob.meas if meas is None else meas
    if split and prob.cal_sigma is not None:
        dvl = prob.on_cal(m)
        out = []
        for pick, use_cal in ((~dvl, False), (dvl, True)):
            if np.any(pick):
                out += _factors(prob, A[pick], b[pick], dim[pick], m.anchor[pick], use_cal)
        return out
    return _factors(prob, A, b, dim, m.anchor, prob.cal_sigma is not None)


def _factors(prob: Problem, A, b, dim, anchor, cal: bool) -> list:
    mask = np.arange(A.shape[1])[None, :] < dim[:, None]
    rows_A = A[mask]
    rows_b = b[mask]
    rows_k = np.repeat(anchor, dim)
    if rows_k.size == 0:
        return []
    cut = np.flatnonzero(np.diff(rows_k)) + 1
    starts = np.concatenate([[0], cut])
    ends = np.concatenate([cut, [rows_k.size]])
    third, cols = (C, slice(15, 15 + prob.n_cal)) if cal else (None, slice(9, 15))
    out = []
    for i0, i1 in zip(starts.tolist(), ends.tolist()):
        k = int(rows_k[i0])
        a = rows_A[i0:i1]
        out.append(gtsam.JacobianFactor(X(k), a[:, 0:6], V(k), a[:, 6:9], third if cal else B(k), a[:, cols],
                                        rows_b[i0:i1], gtsam.noiseModel.Unit.Create(i1 - i0)))
    return out


def imu_graph(prob: Problem, xk: np.ndarray, progress: bool = False) -> gtsam.NonlinearFactorGraph:
    """Priors, the IMU factors of every keyframe interval (bias linearisation point from ``xk``)
    and, for Gauss-Markov biases, the bias steps ``(b(k+1) - phi b(k)) / sd``: linear in the
    biases, so a linear container of the Jacobian factor at zero biases is exact at any values,
    and GTSAM relinearises (and costs) them with the IMU factors, in C++ (rather than building them
    again in Python at every iteration)."""
    graph = priors(prob.x0, prob.sig0)
    if prob.cal_sigma is not None:
        graph.add(gtsam.PriorFactorVector(C, np.zeros(prob.n_cal), gtsam.noiseModel.Diagonal.Sigmas(prob.cal_sigma)))
    rng = range(prob.K - 1)
    if progress:
        rng = tqdm(rng, desc="preintegrating", unit="kf", leave=False)
    for k in rng:
        for f in prob.motion_factors(k, to_bias(xk[k]), to_bias(xk[k + 1]), with_bias_factor=False)[0]:
            graph.add(f)
    if not prob.combined and prob.K > 1:
        phi, sd = prob.bias_steps()
        zero = gtsam.Values()  # one linearisation point for all of them (each takes its two keys)
        b0 = gtsam.imuBias.ConstantBias()
        for k in range(prob.K):
            insert_bias(zero, B(k), b0)
        unit, z6 = gtsam.noiseModel.Unit.Create(6), np.zeros(6)
        for k in range(prob.K - 1):
            graph.add(gtsam.LinearContainerFactor(
                gtsam.JacobianFactor(B(k), np.diag(-phi[k] / sd[k]), B(k + 1), np.diag(1.0 / sd[k]), z6, unit), zero))
    return graph


def _initial_guess(prob: Problem, init: Trajectory | None) -> np.ndarray:
    """Keyframe states from a trajectory (``init``, e.g. the MEKF's), or IMU prediction from x0."""
    cfg = prob.cfg
    if init is None and cfg.init == "mekf":
        raise ValueError("run_batch: [graph] init = \"mekf\" needs the MEKF's trajectory as init= "
                         "(vanav.run(ds, \"batch\") runs the MEKF first and passes it)")
    if init is not None:
        j = np.clip(np.searchsorted(init.t, prob.kf_t - 1e-9), 0, len(init) - 1)
        xk = init.x[j].copy()
        xk[0] = prob.x0
        return xk
    xk = np.empty((prob.K, 16))
    x = prob.x0.copy()
    xk[0] = x
    empty, hs = np.empty((0, 5, 3, 3)), np.empty(0)
    for k in range(1, prob.K):
        kern.propagate(x, prob.t_imu, prob.f_b, prob.w_b, prob.kf_i[k - 1], prob.kf_t[k - 1], prob.kf_t[k], prob.g,
                       cfg.max_imu_dt_s, empty, hs)
        xk[k] = x
    return xk


def _fill_marginals(marg, prob: Problem, values, cov_X, cov_V, stats) -> None:
    # V's marginal alone takes a path in GTSAM that reports indeterminate systems in long
    # DVL-only stretches; the joint (X, V) marginal does not (and costs twice as much)
    for k in range(prob.K):
        cov_X[k] = marg.marginalCovariance(X(k))
        try:
            cov_V[k] = marg.marginalCovariance(V(k))
        except RuntimeError:
            cov_V[k] = marg.jointMarginalCovariance(gtsam.KeyVector([X(k), V(k)])).fullMatrix()[6:9, 6:9]
    if prob.cal_sigma is not None:
        cal, cov = values.atVector(C), marg.marginalCovariance(C)
        if prob.dvl_cal:
            stats.dvl_calibration = DvlCalibration.from_estimate(cal[0:6], cov[0:6, 0:6])
        stats.clock_offsets = prob.clock_offsets(cal, cov)
        stats.camera_extrinsics = prob.camera_extrinsics(cal, cov)
        stats.dvl_lever_arm = prob.dvl_lever_arm(cal, cov)


def _damped(lin, lam: float, K: int, n_cal: int):
    """``lin`` plus Levenberg-Marquardt damping ``lam ||delta||^2`` on every variable."""
    trial = gtsam.GaussianFactorGraph()
    trial.push_back(lin)
    s = np.sqrt(lam)
    if n_cal:
        trial.push_back(gtsam.JacobianFactor(C, s * np.eye(n_cal), np.zeros(n_cal), gtsam.noiseModel.Unit.Create(n_cal)))
    I6, I3, z6, z3 = s * np.eye(6), s * np.eye(3), np.zeros(6), np.zeros(3)
    u6, u3 = gtsam.noiseModel.Unit.Create(6), gtsam.noiseModel.Unit.Create(3)
    for k in range(K):
        trial.push_back(gtsam.JacobianFactor(X(k), I6, z6, u6))
        trial.push_back(gtsam.JacobianFactor(V(k), I3, z3, u3))
        trial.push_back(gtsam.JacobianFactor(B(k), I6, z6, u6))
    return trial


def _calibration(prob: Problem, values) -> np.ndarray | None:
    return values.atVector(C) if prob.cal_sigma is not None else None


def _cost(prob: Problem, graph, values, K):
    """Total cost at ``values``, with the measurement linearisation there (reused if accepted)."""
    xk = states_from_values(values, K)
    lin = prob.linearize(xk, cal=_calibration(prob, values))
    e2, dim = lin[2], lin[4]
    return graph.error(values) + kern.robust_cost(e2, prob.meas.huber, dim), xk, lin


def _chain_ordering(K: int, with_cal: bool) -> gtsam.Ordering:
    """Keyframes in time order (the calibration last): the elimination of a chain, without
    running COLAMD on every iteration."""
    o = gtsam.Ordering()
    for k in range(K):
        o.push_back(X(k))
        o.push_back(V(k))
        o.push_back(B(k))
    if with_cal:
        o.push_back(C)
    return o


def run_batch(ds: Dataset, config: GraphConfig | None = None, init: Trajectory | None = None,
              progress: bool = False) -> Trajectory:
    """Smooth a whole mission; returns the trajectory (IMU rate by default) with marginal 1-sigma.

    ``init``: the trajectory to start from (the MEKF's, for ``[graph] init = "mekf"``, the default;
    :func:`vanav.run` runs the MEKF first and passes it). From the IMU alone (``init = "imu"``)
    with corner factors and bundle poses, a batch on the bundle poses gives the guess first.
    """
    wall0 = time.perf_counter()
    prob = build_problem(ds, config)
    stats = prob.new_stats(BatchStats, "batch")
    tm = stats.timings_s
    tm["problem"] = time.perf_counter() - wall0
    t0 = time.perf_counter()
    if init is None and np.any(prob.meas.sensor == "tag_corners") and ds.tag_pose is not None:
        # the corners are projective: from a guess metres off (the IMU's alone) they can settle
        # on a wrong minimum. The bundle poses, linear in the position, give the guess first
        import dataclasses

        init = run_batch(ds, dataclasses.replace(prob.cfg, tag_factor="bundle-pose", output="keyframes"))
    xk = _initial_guess(prob, init)
    tm["initial_guess"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    graph = imu_graph(prob, xk, progress)
    tm["imu_factors"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    values, xk, mlin = optimise(prob, graph, xk, stats)
    tm["optimise"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    cov_X, cov_V = marginals(prob, graph, values, mlin, stats)
    tm["marginals"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    _, _, e2, wt, dim = mlin
    stats.robust_downweighted = int(np.sum(wt < 1.0))
    stats.unevaluated_measurements = int(np.sum(dim == 0))
    nis = nis_by_sensor(prob, e2, dim)
    stats.updates = {name: int(v.t.size) for name, v in nis.items()}
    traj = keyframe_trajectory(prob, xk, cov_X, cov_V, "batch", True, stats, nis)
    tm["outputs"] = time.perf_counter() - t0
    stats.run_time_s = time.perf_counter() - wall0
    return traj


def optimise(prob: Problem, graph: gtsam.NonlinearFactorGraph, xk: np.ndarray, stats: BatchStats):
    """Gauss-Newton steps from the keyframe states ``xk``, damped (Levenberg-Marquardt) only when a
    step fails to lower the cost; ``(values, xk, measurement linearisation)`` at the solution.
    Fills ``stats``' iterations, convergence, costs and solver fall-backs."""
    cfg, K = prob.cfg, prob.K
    values = gtsam.Values()
    for k in range(K):
        insert_state(values, k, xk[k])
    if prob.cal_sigma is not None:
        values.insert(C, np.zeros(prob.n_cal))
    lam = 0.0
    lm = cfg.optimizer == "levenberg-marquardt"
    ordering = _chain_ordering(K, prob.cal_sigma is not None)
    cost, xk, mlin = _cost(prob, graph, values, K)
    stats.initial_cost = float(cost)
    for it in range(int(cfg.max_iterations)):
        stats.iterations = it + 1
        lin = _linear_system(prob, graph, values, mlin)
        accepted = False
        for _ in range(8):  # damping attempts
            trial = lin if lam == 0.0 else _damped(lin, lam, K, prob.n_cal)
            try:
                delta = trial.optimize(ordering)
            except RuntimeError:  # Cholesky calls it indeterminate: QR, then damping
                try:
                    delta = trial.optimize(gtsam.EliminateQR)
                    stats.qr_steps += 1
                except RuntimeError as exc:
                    stats.solver_failures.append(str(exc).strip().splitlines()[0][:120])
                    lam = max(lam * 10.0, 1e-3)
                    continue
            new_values = values.retract(delta)
            new_cost, new_xk, new_mlin = _cost(prob, graph, new_values, K)
            if new_cost <= cost or not lm:
                accepted = True
                break
            if new_cost - cost < cfg.tolerance * cost:  # at the optimum within the tolerance
                break
            lam = max(lam * 10.0, 1e-4)
        if not accepted:
            stats.converged = True
            break
        rel = (cost - new_cost) / max(cost, 1e-300)
        # the decrease the linear model predicts for this step: when it is below the tolerance the
        # step lands on the optimum, and another iteration would only confirm it
        zero = gtsam.VectorValues(delta)
        zero.setZero()
        predicted = (trial.error(zero) - trial.error(delta)) / max(cost, 1e-300)
        values, xk, cost, mlin = new_values, new_xk, new_cost, new_mlin
        lam = lam / 10.0 if lam > 1e-6 else 0.0
        if abs(rel) < cfg.tolerance or predicted < cfg.tolerance or delta.norm() < 1e-9:
            stats.converged = True
            break
    stats.final_cost = float(cost)
    return values, xk, mlin


def _linear_system(prob: Problem, graph, values, mlin) -> gtsam.GaussianFactorGraph:
    """The IMU factors and priors linearised by GTSAM, with the measurement factors of ``mlin``."""
    lin = graph.linearize(values)
    A, b, _, _, dim = mlin
    for f in measurement_factors(prob, A, b, dim):
        lin.push_back(f)
    return lin


def marginals(prob: Problem, graph, values, mlin, stats: BatchStats) -> tuple[np.ndarray, np.ndarray]:
    """Every keyframe's pose (K x 6 x 6) and velocity (K x 3 x 3) marginal at the solution (NaN,
    with a warning, where GTSAM cannot give them); the DVL calibration's into ``stats``."""
    K = prob.K
    lin = _linear_system(prob, graph, values, mlin)
    cov_X = np.empty((K, 6, 6))
    cov_V = np.empty((K, 3, 3))
    try:
        try:
            marg = gtsam.Marginals(lin, values)
            _fill_marginals(marg, prob, values, cov_X, cov_V, stats)
        except RuntimeError:
            # Cholesky calls it indeterminate when the information spans too many decades (a long
            # DVL-only mission: metres of position against the 1e14 of the bias steps): QR
            marg = lin.eliminateMultifrontal(None, gtsam.EliminateQR)
            stats.marginals_by_qr = True
            _fill_marginals(marg, prob, values, cov_X, cov_V, stats)
    except RuntimeError as exc:
        warnings.warn(f"{prob.ds.name}: batch marginals failed ({str(exc).strip().splitlines()[0]}); 1-sigma set to NaN",
                      DataWarning, stacklevel=3)
        cov_X[:] = np.nan
        cov_V[:] = np.nan
    return cov_X, cov_V
