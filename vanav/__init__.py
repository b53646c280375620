"""vanav: visual-acoustic navigation for small unmanned surface vehicles in harbors.

GNSS-free state estimation from an IMU, a Doppler velocity log and AprilTag bundle poses,
after Volden, Cabecinhas, Pascoal and Fossen, Ocean Engineering 280 (2023) 114675.

Conventions (everywhere): NED navigation frame with its origin at the reference tag, FRD body
frame, Hamilton scalar-first quaternions ``q_b^n``, ZYX Euler angles, SI units and radians.

>>> import vanav
>>> ds = vanav.simulate("exp2", seed=0)      # or vanav.load("mission_dir")
"""

from vanav.dataset import Dataset, load
from vanav.errors import DataWarning, InputError, VanavError
from vanav.compare import compare
from vanav.evaluate import evaluate
from vanav.run import run
from vanav.sim import simulate
from vanav.trajectory import Trajectory, load_trajectory
from vanav.suite import Suite, default_suite, load_suite, save_suite

__version__ = "0.1.0"

__all__ = ["Dataset", "load", "simulate", "run", "evaluate", "compare", "Trajectory", "load_trajectory", "Suite", "default_suite", "load_suite", "save_suite",
           "InputError", "VanavError", "DataWarning", "__version__"]
