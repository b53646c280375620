"""The shared layer's compiled kernels (numba), grouped by concern.

* :mod:`~vanav.models.kernels.linalg` -- 3-vector and 3x3 products, skew, Cholesky of a block;
* :mod:`~vanav.models.kernels.rotation` -- quaternions and rotations (the :mod:`vanav.geometry`
  twins for one quaternion);
* :mod:`~vanav.models.kernels.ins` -- the INS mechanisation and its transition blocks;
* :mod:`~vanav.models.kernels.aids` -- every aid's prediction, residual and Jacobian;
* :mod:`~vanav.models.kernels.camera` -- tag corners through the camera model.

Names: a kernel that returns its result has the name of its :mod:`vanav.geometry` twin (or says
what it computes); one that writes into arrays the caller gives ends in ``_into``. None of them
allocates in the backends' hot loops except where it returns a small array.
"""

import hashlib
from pathlib import Path

_HERE = Path(__file__).resolve().parent
#: the kernels' sources: a compiled function that calls them was compiled with them as they were
SOURCES_SHA1 = hashlib.sha1(b"".join(p.read_bytes() for p in sorted(_HERE.glob("*.py")))).hexdigest()


def drop_stale_caches(module_file: str) -> None:
    """numba's cache (``cache=True``) checks only a function's own source file, so a kernel of
    this package that it calls, once changed, would stay compiled in as it was: wrong answers,
    silently. The numba caches of ``module_file`` are dropped (recompiled at first use) whenever
    these kernels' sources differ from those they were compiled with."""
    cache = Path(module_file).resolve().parent / "__pycache__"
    stem = Path(module_file).stem
    stamp = cache / f"{stem}.kernels-sha1"
    try:
        if stamp.read_text() == SOURCES_SHA1:
            return
    except OSError:
        pass
    for f in list(cache.glob(f"{stem}.*.nbi")) + list(cache.glob(f"{stem}.*.nbc")):
        f.unlink(missing_ok=True)
    try:
        cache.mkdir(exist_ok=True)
        stamp.write_text(SOURCES_SHA1)
    except OSError:  # a read-only install: numba then caches elsewhere, or not at all
        pass


for _m in ("aids", "camera", "ins", "linalg", "rotation"):  # they call one another
    drop_stale_caches(str(_HERE / f"{_m}.py"))

from vanav.models.kernels.aids import (AID_BEAM, AID_CORNERS, AID_DIMS, AID_POSE, AID_DVL, AID_GRAVITY, AID_HEADING, AID_POSITION, AID_VELOCITY,  # noqa: E402
                                       dvl_body_velocity, eval_aid_into, pose_rows_into, yaw_exact_row_into,
                                       yaw_paper_row_into)
from vanav.models.kernels.camera import CAM_PARAMS, corner_rows_into, project_into  # noqa: E402
from vanav.models.kernels.ins import (INS_NBLK, INS_R, INS_RSF, INS_RSFSW, INS_SW, INS_SW2, ins_blocks_into,  # noqa: E402
                                      ins_mechanise_into)
from vanav.models.kernels.linalg import cholesky_into, cross3, mm3, mv3, skew  # noqa: E402
from vanav.models.kernels.rotation import (half_sinc, quat_exp, quat_log, quat_mul, quat_retract_into,  # noqa: E402
                                           quat_to_rot, quat_to_rot_into, ssa)

# (drop_stale_caches and SOURCES_SHA1 are the cache's housekeeping, not kernels)
__all__ = ["AID_BEAM", "AID_CORNERS", "AID_DIMS", "AID_POSE", "pose_rows_into", "AID_DVL", "AID_GRAVITY", "AID_HEADING", "AID_POSITION", "AID_VELOCITY", "dvl_body_velocity",
           "eval_aid_into", "yaw_exact_row_into", "yaw_paper_row_into", "CAM_PARAMS", "corner_rows_into", "project_into", "INS_NBLK", "INS_R", "INS_RSF", "INS_RSFSW",
           "INS_SW", "INS_SW2", "ins_blocks_into", "ins_mechanise_into", "cholesky_into", "cross3", "mm3", "mv3", "skew",
           "half_sinc", "quat_exp", "quat_log", "quat_mul", "quat_retract_into", "quat_to_rot", "quat_to_rot_into", "ssa"]
