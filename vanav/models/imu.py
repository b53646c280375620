"""The IMU model: frame, range, noise densities and the first-order Gauss-Markov biases.

Bias dynamics, eqs. (15) and (17): ``b_dot = -b / T + w_b`` with ``w_b`` white of
density ``*_random_walk``. Measurement: ``f_imu = f_b + b_acc + n_a``,
``w_imu = w_b + b_gyro + n_g`` (body frame after the IMU-to-body rotation), where
``n`` is white with the ``*_noise_density`` (Kalibr/GTSAM convention).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from vanav.suite import ImuConfig

__all__ = ["ImuModel", "specific_force", "gauss_markov_step"]


def specific_force(R_bn: np.ndarray, a_n: np.ndarray, g: float) -> np.ndarray:
    """Specific force in the body frame, ``f_b = R^T (a_n - g_n)``, ``g_n = [0, 0, g]`` (NED)."""
    g_n = np.array([0.0, 0.0, g])
    return np.einsum("...ji,...j->...i", R_bn, np.asarray(a_n) - g_n)


def gauss_markov_step(T: float, density: float, h: float) -> tuple[float, float]:
    """Exact discretisation of ``b_dot = -b/T + w``: ``b_k+1 = phi b_k + e``, returns ``(phi, std(e))``."""
    phi = math.exp(-h / T)
    var = density**2 * T / 2.0 * (1.0 - phi * phi)
    return phi, math.sqrt(var)


@dataclass(frozen=True)
class ImuModel:
    """IMU noise and frame, from ``[imu]`` of the suite."""

    accel_noise_density: float
    gyro_noise_density: float
    accel_random_walk: float
    gyro_random_walk: float
    t_acc_s: float = 1000.0
    t_gyro_s: float = 1000.0
    R_imu_to_body: np.ndarray = field(default_factory=lambda: np.eye(3))
    accel_range_m_s2: float = 8.0 * 9.80665
    gyro_range_rad_s: float = math.radians(100.0)

    @classmethod
    def from_config(cls, cfg: ImuConfig) -> "ImuModel":
        return cls(
            cfg.accel_noise_density,
            cfg.gyro_noise_density,
            cfg.accel_random_walk,
            cfg.gyro_random_walk,
            cfg.t_acc_s,
            cfg.t_gyro_s,
            cfg.R_imu_to_body,
            cfg.accel_range_m_s2,
            math.radians(cfg.gyro_range_deg_s),
        )

    def to_body(self, f_imu: np.ndarray, w_imu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rotate IMU-frame samples ``(..., 3)`` into the body frame."""
        Rb = self.R_imu_to_body
        return np.asarray(f_imu) @ Rb.T, np.asarray(w_imu) @ Rb.T

    def from_body(self, f_b: np.ndarray, w_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of :meth:`to_body`."""
        Rb = self.R_imu_to_body
        return np.asarray(f_b) @ Rb, np.asarray(w_b) @ Rb

    def in_range(self, f_imu: np.ndarray, w_imu: np.ndarray) -> np.ndarray:
        """True where every axis is inside the sensor's measurement range."""
        return np.all(np.abs(f_imu) <= self.accel_range_m_s2, axis=-1) & np.all(
            np.abs(w_imu) <= self.gyro_range_rad_s, axis=-1
        )

    def noise_densities(self) -> np.ndarray:
        """The 12 white-noise densities in the order of ``w`` in eq. (34):
        accel, accel bias, gyro, gyro bias (three axes each)."""
        return np.repeat(
            [self.accel_noise_density, self.accel_random_walk, self.gyro_noise_density, self.gyro_random_walk], 3
        )

    def Q_continuous(self) -> np.ndarray:
        """Power spectral density matrix ``Q`` (12x12, diagonal) of eq. (34)'s ``w``."""
        return np.diag(self.noise_densities() ** 2)

    def white_noise_std(self, h: float) -> tuple[float, float]:
        """Per-sample standard deviations ``(accel, gyro)`` of the white noise at interval ``h``."""
        return self.accel_noise_density / math.sqrt(h), self.gyro_noise_density / math.sqrt(h)
