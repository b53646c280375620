"""The shared layer's compiled kernels (numba), grouped by concern.

* :mod:`~vanav.models.kernels.linalg` -- 3-vector and 3x3 products, skew, Cholesky of a block;
* :mod:`~vanav.models.kernels.rotation` -- quaternions and rotations (the :mod:`vanav.geometry`
  twins for one quaternion);
* :mod:`~vanav.models.kernels.ins` -- the INS mechanisation and its transition blocks;
* :mod:`~vanav.models.kernels.aids` -- every aid's prediction, residual and Jacobian.

Names: a kernel that returns its result has the name of its :mod:`vanav.geometry` twin (or says
what it computes); one that writes into arrays the caller gives ends in ``_into``. None of them
allocates in the backends' hot loops except where it returns a small array.
"""

from vanav.models.kernels.aids import (AID_DIMS, AID_DVL, AID_GRAVITY, AID_HEADING, AID_POSITION, AID_VELOCITY,
                                       dvl_body_velocity, eval_aid_into, yaw_exact_row_into, yaw_paper_row_into)
from vanav.models.kernels.ins import INS_NBLK, INS_R, INS_RSF, INS_RSFSW, INS_SW, INS_SW2, ins_blocks_into, ins_mechanise_into
from vanav.models.kernels.linalg import cholesky_into, cross3, mm3, mv3, skew
from vanav.models.kernels.rotation import (half_sinc, quat_exp, quat_log, quat_mul, quat_retract_into, quat_to_rot,
                                           quat_to_rot_into, ssa)

__all__ = ["AID_DIMS", "AID_DVL", "AID_GRAVITY", "AID_HEADING", "AID_POSITION", "AID_VELOCITY", "dvl_body_velocity",
           "eval_aid_into", "yaw_exact_row_into", "yaw_paper_row_into", "INS_NBLK", "INS_R", "INS_RSF", "INS_RSFSW",
           "INS_SW", "INS_SW2", "ins_blocks_into", "ins_mechanise_into", "cholesky_into", "cross3", "mm3", "mv3", "skew",
           "half_sinc", "quat_exp", "quat_log", "quat_mul", "quat_retract_into", "quat_to_rot", "quat_to_rot_into", "ssa"]
