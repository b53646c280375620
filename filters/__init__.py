"""vanav.filters: the real-time path, the multiplicative EKF of Algorithm 2.

* :class:`Mekf` -- streaming, one IMU sample per :meth:`Mekf.step`;
* :class:`MekfConfig` -- dropout, dead reckoning, gates, gravity aid (``[mekf]`` in suite.toml);
* :class:`RealtimeMekf` -- asynchronous sensors on the vehicle, late aids rolled back in;
* :func:`run_mekf` -- batch replay of a Dataset through the same compiled core;
* :func:`stream_mekf` -- a Dataset through the streaming filter, with its full covariance.

Installed as ``vanav.filters`` (setuptools ``package-dir``). The filter reads only the
shared sensor-model layer (:mod:`vanav.models`).
"""

from vanav.filters.mekf import MODE_NAMES, Mekf, MekfConfig
from vanav.filters.realtime import RealtimeMekf
from vanav.filters.replay import initial_state, run_mekf, schedule_aids, stream_mekf

__all__ = ["Mekf", "MekfConfig", "MODE_NAMES", "RealtimeMekf", "run_mekf", "schedule_aids", "initial_state", "stream_mekf"]
