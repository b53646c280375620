"""The factor graphs' settings: the ``[graph]`` section of suite.toml."""

from __future__ import annotations

from dataclasses import dataclass, field

from vanav.errors import InputError
from vanav.measurements import AID_STREAMS, SENSORS
from vanav.suite import Suite, check_settings, extension_table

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
    "tag_factor": ("auto", "corners", "bundle-pose", "full-pose"),
    "clock_offsets": ("off", "estimate"),
    "camera_extrinsics": ("off", "estimate"),
    "dvl_lever_arm": ("off", "estimate"),
}


@dataclass(frozen=True)
class GraphConfig:
    """Factor-graph settings: the ``[graph]`` section of suite.toml (a vanav extension).

    Every field is documented once, in the ``[graph]`` table of the README (a test holds the
    table and these fields to the same names and defaults). Values are checked here.
    """

    keyframe_hz: float = 10.0
    lag_s: float = 5.0
    aids: tuple = ("dvl", "tags")
    use_front_end_cov: bool = True
    tag_factor: str = "auto"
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
    clock_offsets: str = "off"
    clock_offset_sigma_s: float = 0.05
    camera_extrinsics: str = "off"
    extrinsics_sigma_deg: float = 2.0
    extrinsics_sigma_m: float = 0.1
    dvl_lever_arm: str = "off"
    lever_arm_sigma_m: float = 0.1
    integration_sigma: float = 1e-4
    max_imu_dt_s: float = 0.05
    gap_accel_psd: float = 0.2
    gap_gyro_psd: float = 0.003

    def __post_init__(self):
        check_settings("graph", self, {"lag_s": (0.0, 1e5), "tolerance": (0.0, 1.0), "max_iterations": (1, 10000),
                                       "relinearize_rad": (0.0, 3.2), "relinearize_m_s": (0.0, 100.0),
                                       "relinearize_every_s": (0.0, 1e5), "covariance_every_s": (0.0, 1e5),
                                       "marginalize_every_s": (0.0, 1e5), "integration_sigma": (0.0, 1.0), "clock_offset_sigma_s": (0.0, 1.0), "extrinsics_sigma_deg": (0.0, 90.0),
                                       "extrinsics_sigma_m": (0.0, 10.0),
                                       "lever_arm_sigma_m": (0.0, 10.0),
                                       "max_imu_dt_s": (0.0, 10.0), "gap_accel_psd": (0.0, 1e3),
                                       "gap_gyro_psd": (0.0, 10.0)},
                       positive=("lag_s", "tolerance", "relinearize_rad", "relinearize_m_s", "relinearize_every_s",
                                 "covariance_every_s", "integration_sigma", "max_imu_dt_s", "clock_offset_sigma_s",
                                 "extrinsics_sigma_deg", "extrinsics_sigma_m", "lever_arm_sigma_m"))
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
            if k not in SENSORS:
                raise InputError(f"[graph] huber.{k}: not a sensor (one of {', '.join(SENSORS)})")
            if v is not None and not (float(v) >= 0.0):
                raise InputError(f"[graph] huber.{k}: {v!r} must be >= 0 (0: none)")
        if int(self.max_iterations) < 1:
            raise InputError("[graph] max_iterations must be >= 1")

    @classmethod
    def from_suite(cls, suite: Suite, **changes) -> "GraphConfig":
        return cls(**{**extension_table(suite, "graph", cls), **changes})


