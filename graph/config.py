"""The factor graphs' settings: the ``[graph]`` section of suite.toml."""

from __future__ import annotations

from dataclasses import dataclass, field

from vanav.errors import InputError
from vanav.measurements import AID_STREAMS
from vanav.suite import Suite, extension_table

__all__ = ["GraphConfig"]


#: the settings that take one of a few words, and those words (the first is the default)
_CHOICES = {
    "optimizer": ("levenberg-marquardt", "gauss-newton"),
    "init": ("mekf", "imu"),
    "output": ("imu", "keyframes"),
    "bias_model": ("gauss-markov", "random-walk"),
    "factorization": ("qr", "cholesky"),
    "dvl_calibration": ("auto", "off"),
    "heading_gradient": ("exact", "paper"),
}


@dataclass(frozen=True)
class GraphConfig:
    """Factor-graph settings (the ``[graph]`` section of suite.toml, a vanav extension).

    * ``keyframe_hz``: keyframe rate (default 10 Hz); ``lag_s``: fixed-lag window (default 5 s);
    * ``aids``: the streams used (as ``[mekf]``); ``use_front_end_cov``, ``heading_gradient``:
      as ``[mekf]``, so both backends see the same measurements;
    * ``huber``: Huber threshold (in sigmas of the whitened residual) per sensor name
      (``dvl``, ``tag_position``, ``tag_heading``, ``gnss``, ``position``); absent = Gaussian;
    * ``optimizer``: ``"levenberg-marquardt"`` (default) or ``"gauss-newton"`` for the batch;
      ``max_iterations``, ``tolerance`` (relative cost decrease that ends it);
    * ``init``: the batch's initial guess, ``"mekf"`` (default) or ``"imu"`` (IMU prediction
      from the initial state alone);
    * ``output``: ``"imu"`` (every IMU sample, default) or ``"keyframes"``;
    * ``relinearize_rad``, ``relinearize_m_s``: the fixed-lag smoother relinearises a
      measurement factor when its keyframe's attitude or velocity moved this far from the
      linearisation point (checked every ``relinearize_every_s``);
    * ``bias_model``: ``"gauss-markov"`` (default: the paper's first-order Gauss-Markov biases,
      eqs. (15), (17), as the MEKF -- a ``gtsam.ImuFactor`` per interval and a linear factor
      ``b(k+1) = exp(-dt/T) b(k) + w``) or ``"random-walk"`` (``gtsam.CombinedImuFactor``);
    * ``dvl_calibration``: ``"auto"`` (default) estimates the DVL's residual scale factors and
      misalignment (one 6-vector for the mission, prior from ``[dvl] scale_sigma`` and
      ``misalignment_sigma_deg``) when the suite gives them; ``"off"`` never does;
    * ``factorization``: iSAM2's, ``"qr"`` (default, robust) or ``"cholesky"`` (faster; with the
      DVL calibration estimated it reports indeterminate systems that are not, and restarts);
    * ``covariance_every_s``: the fixed-lag smoother's marginal covariances are computed this
      often (iSAM2: about 0.1 ms for the newest keyframe, a few ms for the first of the old keyframes
      leaving the window together) and interpolated between;
    * ``marginalize_every_s``: the fixed-lag smoother marginalises old keyframes a block of this
      length (at most ``lag_s``) at a time (the window spans ``lag_s`` to ``lag_s + marginalize_every_s``): iSAM2
      re-eliminates the whole window whenever it marginalises (on exp1-s3 the updates took 3.1 s
      marginalising at every keyframe, 0.5 s in 2.5-s blocks), and the first marginal asked of a
      leaving block recomputes the Bayes tree's shortcuts down the window; 1-s blocks take 1.5x
      the time of the default 2.5 s, 5-s blocks are no faster; 0 = at every update;
    * ``integration_sigma``: GTSAM's preintegration integration noise [m/s/sqrt(Hz)];
    * ``max_imu_dt_s``: longer IMU intervals are gaps, bridged in sub-steps and counted.
    """

    keyframe_hz: float = 10.0
    lag_s: float = 5.0
    aids: tuple = ("dvl", "tags")
    use_front_end_cov: bool = True
    heading_gradient: str = "exact"
    huber: dict = field(default_factory=dict)
    optimizer: str = "levenberg-marquardt"
    max_iterations: int = 20
    tolerance: float = 1e-5
    init: str = "mekf"
    output: str = "imu"
    relinearize_rad: float = 0.002
    relinearize_m_s: float = 0.02
    relinearize_every_s: float = 1.0
    covariance_every_s: float = 0.5
    marginalize_every_s: float = 2.5
    factorization: str = "qr"
    bias_model: str = "gauss-markov"
    dvl_calibration: str = "auto"
    integration_sigma: float = 1e-4
    max_imu_dt_s: float = 0.05

    def __post_init__(self):
        if not (0.1 <= self.keyframe_hz <= 1000.0):
            raise InputError(f"[graph] keyframe_hz: {self.keyframe_hz!r} is not in [0.1, 1000]")
        if not (self.lag_s > 0.0):
            raise InputError(f"[graph] lag_s: {self.lag_s!r} must be > 0")
        if not (self.marginalize_every_s >= 0.0):
            raise InputError(f"[graph] marginalize_every_s: {self.marginalize_every_s!r} must be >= 0")
        for key, allowed in _CHOICES.items():
            if getattr(self, key) not in allowed:
                raise InputError(f"[graph] {key}: {getattr(self, key)!r} is not {' or '.join(allowed)}")
        unknown = set(self.aids) - set(AID_STREAMS)
        if unknown:
            raise InputError(f"[graph] aids: unknown stream(s) {', '.join(sorted(unknown))}")
        for k, v in self.huber.items():
            if v is not None and not (float(v) > 0.0):
                raise InputError(f"[graph] huber.{k}: {v!r} must be > 0")
        if int(self.max_iterations) < 1:
            raise InputError("[graph] max_iterations must be >= 1")

    @classmethod
    def from_suite(cls, suite: Suite, **changes) -> "GraphConfig":
        return cls(**{**extension_table(suite, "graph", cls), **changes})


