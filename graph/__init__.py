"""vanav.graph: the factor-graph backends on GTSAM IMU preintegration.

* :func:`run_batch` -- the whole mission after the fact (full smoother, every keyframe's marginals);
* :func:`run_fixed_lag` -- online, an ``IncrementalFixedLagSmoother`` as the MEKF's comparator;
* :class:`OnlineFixedLag` -- the same smoother fed sample by sample (on the vehicle: ``vanav live
  --backends mekf,fixed-lag``);
* :class:`GraphConfig` -- keyframes, lag, robust noise, optimiser (``[graph]`` in suite.toml).

Installed as ``vanav.graph`` (setuptools ``package-dir``). Both read the shared sensor-model
layer (:mod:`vanav.models`, :mod:`vanav.measurements`) as the MEKF does.
"""

from vanav.graph.config import GraphConfig
from vanav.graph.batch import run_batch
from vanav.graph.fixed_lag import run_fixed_lag
from vanav.graph.online import KeyframeEstimate, OnlineFixedLag

__all__ = ["GraphConfig", "KeyframeEstimate", "OnlineFixedLag", "run_batch", "run_fixed_lag"]
