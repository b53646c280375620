"""vanav.filters: the real-time estimators (the multiplicative EKF of Algorithm 2).

Installed as ``vanav.filters`` (setuptools ``package-dir``). The filter reads only the
shared sensor-model layer (:mod:`vanav.models`); it arrives with the MEKF work.
"""

__all__: list[str] = []
