"""The MEKF against the MSS reference filter ins_mekf_psi.m (Aug. 2022), run under Octave.

Same inputs and tuning (zero lever arm; position, NED velocity, gravity and heading stacked
at the same instants; discrete Qd): states to 1e-9 and diag(P) to 1e-9 relative over 600 steps.
See tests/data/mss/README.md for how the reference was made.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from vanav.filters import Mekf, MekfConfig
from vanav.models import GravityAid, HeadingAid, PositionAid, VelocityAid

DATA = Path(__file__).parent / "data" / "mss"


def _load(name):
    return np.loadtxt(DATA / name, delimiter=",", skiprows=1)


def test_mekf_reproduces_mss_ins_mekf_psi():
    D = _load("inputs.csv")
    ref = _load("reference.csv")
    x0 = np.array([0, 0, 0, 0.5, 0.2, 0, 0, 0, 0, math.cos(1.25), 0, 0, math.sin(1.25), 0, 0, 0])
    P0 = np.diag([1.6e-5] * 3 + [1.6e-5] * 3 + [3e-6] * 3 + [5e-8] * 3 + [2.5e-7] * 3) * 1e3
    Qd = np.diag([1.333e-4] * 3 + [8.32e-6] * 3 + [2.618e-5] * 3 + [6.55e-7] * 3)
    Rd = [1e-3] * 3, [1e-4] * 3, [1e-3] * 3, 1e-4
    f = Mekf(x0, P0, Qd, t_acc_s=1000.0, t_gyro_s=1000.0, latitude_rad=math.radians(63.4396),
             config=MekfConfig.paper(dead_reckoning="off", gravity_aid="never"))
    states, pdiag = [], []
    for row in D:
        h, fi, wi, aid = row[1], row[2:5], row[5:8], row[8]
        aids = []
        if aid == 1:
            aids = [PositionAid(row[9:12], Rd[0]), VelocityAid(row[12:15], Rd[1]), GravityAid(Rd[2]),
                    HeadingAid(row[15], Rd[3], gradient="paper")]
        f.step(fi, wi, h, aids)
        states.append(f.x.copy())
        pdiag.append(np.diag(f.P).copy())
    states, pdiag = np.array(states), np.array(pdiag)
    assert len(states) == 600
    np.testing.assert_allclose(states, ref[:, :16], rtol=0, atol=1e-9)
    np.testing.assert_allclose(pdiag, ref[:, 16:], rtol=1e-9, atol=0)
    # the reference exercised the filter: the biases moved and the covariance shrank
    assert np.abs(ref[-1, 6:9]).max() > 1e-3 and ref[-1, 16] < 0.1 * ref[0, 16]
