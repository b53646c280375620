"""vanav: visual-acoustic navigation for small unmanned surface vehicles in harbors.

GNSS-free state estimation from an IMU, a Doppler velocity log and AprilTag bundle poses,
after Volden, Cabecinhas, Pascoal and Fossen, Ocean Engineering 280 (2023) 114675.

Conventions (everywhere): NED navigation frame with its origin at the reference tag, FRD body
frame, Hamilton scalar-first quaternions ``q_b^n``, ZYX Euler angles, SI units and radians.

>>> import vanav
>>> ds = vanav.simulate("exp2", seed=0)      # or vanav.load("mission_dir")
"""

import importlib
import sys
import types

__version__ = "0.1.0"

# the public names, each loaded from its module at first use: ``import vanav`` itself costs nothing,
# so the ``vanav`` command has its signal handlers in place before numpy, GTSAM or numba load
_EXPORTS = {
    "Dataset": "vanav.dataset", "load": "vanav.dataset",
    "DataWarning": "vanav.errors", "InputError": "vanav.errors", "VanavError": "vanav.errors",
    "compare": "vanav.compare", "evaluate": "vanav.evaluate", "run": "vanav.run", "simulate": "vanav.sim",
    "Trajectory": "vanav.trajectory", "load_trajectory": "vanav.trajectory",
    "Suite": "vanav.suite", "default_suite": "vanav.suite", "load_suite": "vanav.suite", "save_suite": "vanav.suite",
}

__all__ = ["Dataset", "load", "simulate", "run", "evaluate", "compare", "Trajectory", "load_trajectory", "Suite",
           "default_suite", "load_suite", "save_suite", "InputError", "VanavError", "DataWarning", "__version__"]


def __getattr__(name: str):
    mod = _EXPORTS.get(name)
    if mod is not None:
        value = getattr(importlib.import_module(mod), name)
    else:
        try:  # a submodule: vanav.geometry, vanav.models, ...
            value = importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"{__name__}.{name}":
                raise
            raise AttributeError(f"module 'vanav' has no attribute {name!r}") from None
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))


class _Package(types.ModuleType):
    """``vanav.run``, ``vanav.evaluate`` and ``vanav.compare`` are the functions: their modules share
    their names, and loading a submodule would otherwise make the package's name the module."""

    def __setattr__(self, name, value):
        if isinstance(value, types.ModuleType) and _EXPORTS.get(name) == value.__name__:
            value = getattr(value, name)
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
