"""Eq. 24 and the prediction in the semi-implicit step's layout against a planar
form (issue 14 item 3; README section 6.4): on arrays of one rank's share of the
1025^2 benchmark (525825 nodes), the CPU time (process_time, median of 40) of
  now:    (n, 3) operations in one buffer, each result transposed once into the
          (3, n) planes (timestep/semi_implicit.py);
  planar: each plane computed from the (n, 3) arrays' strided columns, no transpose.
Both give bitwise the same planes.   python runs/benchmarks/rhs_layout.py
"""
import subprocess
import time

import numpy as np

n = 525825
rng = np.random.default_rng(1)
R, V, F = rng.random((n, 3)), rng.random((n, 3)), rng.random((n, 3))
B, X, G, T = np.empty((3, n)), np.empty((3, n)), np.empty((n, 3)), np.empty(n)
k1, c, dt = 0.3, 7.0, 0.01


def t(f, rep=40):
    ts = []
    for _ in range(rep):
        t0 = time.process_time()
        f()
        ts.append(time.process_time() - t0)
    return np.median(ts) * 1e3


def now():
    np.multiply(V, k1, out=G)
    G[...] += F
    G[...] += np.multiply(R, c, out=X.reshape(R.shape))
    B[...] = G.T
    np.multiply(V, dt, out=G)
    G[...] += R
    X[...] = G.T


def planar():
    for k in range(3):
        b = B[k]
        np.multiply(V[:, k], k1, out=b)
        b += F[:, k]
        b += np.multiply(R[:, k], c, out=T)
        x = X[k]
        np.multiply(V[:, k], dt, out=x)
        x += R[:, k]


print("uptime: " + subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
for i in range(3):
    a, b = t(now), t(planar)
    print(f"now {a:.2f} ms  planar {b:.2f} ms  (planar / now {b / a:.2f})")
now()
B0, X0 = B.copy(), X.copy()
planar()
print("bitwise the same:", np.array_equal(B, B0) and np.array_equal(X, X0))
print("uptime after: " + subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
