"""Write inputs.csv: the IMU samples, intervals and aiding measurements of the MSS comparison.

Deterministic (a fixed NumPy seed); varied intervals h around 4 ms; aiding (position, NED
velocity, gravity, heading stacked) at every 5th step. Run from this folder:

    python make_inputs.py && octave --no-gui --quiet run_mss.m /path/to/MSS-2022-08/GNC
"""

import numpy as np

rng = np.random.default_rng(20220830)
n = 600
k = np.arange(n)
t = 0.004 * k
h = 0.004 + rng.uniform(-4e-4, 4e-4, n)
# a gently manoeuvring vehicle: specific force about -g plus accelerations, rates of a few deg/s
f = np.column_stack([0.3 * np.sin(0.5 * t) + 0.05, 0.2 * np.cos(0.3 * t), -9.82 + 0.1 * np.sin(2.0 * t)])
f += rng.normal(0, 0.02, (n, 3))
w = np.column_stack([0.02 * np.sin(1.3 * t), 0.015 * np.cos(0.9 * t), 0.05 + 0.03 * np.sin(0.4 * t)])
w += rng.normal(0, 0.002, (n, 3))
aid = (k % 5 == 0).astype(int)
y_pos = np.column_stack([0.5 * t, 0.2 * t, 0.01 * np.sin(t)]) + rng.normal(0, 0.05, (n, 3))
y_vel = np.column_stack([np.full(n, 0.5), np.full(n, 0.2), 0.01 * np.cos(t)]) + rng.normal(0, 0.02, (n, 3))
y_psi = 2.5 + 0.05 * t + rng.normal(0, 0.01, n)  # near +-180 deg wraps are exercised by ssa
data = np.column_stack([k, h, f, w, aid, y_pos, y_vel, y_psi])
header = "k,h,fx,fy,fz,wx,wy,wz,aid,pn,pe,pd,vn,ve,vd,psi"
np.savetxt("inputs.csv", data, delimiter=",", header=header, comments="", fmt="%.17g")
