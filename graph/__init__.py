"""vanav.graph: the GTSAM factor-graph backends (fixed-lag and full-batch smoothers).

Installed as ``vanav.graph`` (setuptools ``package-dir``). The factors call the shared
sensor-model layer (:mod:`vanav.models`); they arrive with the factor-graph work.
"""

__all__: list[str] = []
