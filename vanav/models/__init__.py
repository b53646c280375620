"""The shared sensor-model layer: every measurement's math, written once for both backends.

* :mod:`~vanav.models.state` -- the navigation state and the error-state convention
  ``[dp_n, dv_n, db_acc, dtheta, db_gyro]``;
* :mod:`~vanav.models.aids` -- aiding measurements (prediction, Jacobian, residual, noise);
* :mod:`~vanav.models.imu`, :mod:`~vanav.models.dvl`, :mod:`~vanav.models.tags`,
  :mod:`~vanav.models.position` -- the sensors' extrinsics, noise and acceptance rules.
"""

from vanav.models.aids import Aid, BeamAid, DvlAid, GravityAid, HeadingAid, PositionAid, VelocityAid, noise_matrix
from vanav.models.dvl import DVL_REJECT_REASONS, DvlModel
from vanav.models.imu import ImuModel, gauss_markov_step, specific_force
from vanav.models.position import GnssModel
from vanav.models.state import IDX_BA, IDX_BG, IDX_P, IDX_TH, IDX_V, N_ERR, ImuSample, NavState
from vanav.models.tags import CORNER_REJECT_REASONS, TAG_REJECT_REASONS, TagBundleModel, TagCornerModel, TagPose, TagSite

__all__ = [
    "Aid", "PositionAid", "VelocityAid", "DvlAid", "BeamAid", "GravityAid", "HeadingAid", "noise_matrix",
    "DvlModel", "DVL_REJECT_REASONS", "ImuModel", "gauss_markov_step", "specific_force", "GnssModel",
    "NavState", "ImuSample", "IDX_P", "IDX_V", "IDX_BA", "IDX_TH", "IDX_BG", "N_ERR",
    "TagBundleModel", "TagSite", "TagPose", "TAG_REJECT_REASONS", "TagCornerModel", "CORNER_REJECT_REASONS",
]
