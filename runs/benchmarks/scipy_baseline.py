"""A straightforward serial scipy.sparse implementation of the semi-implicit step
(docs/model.md sections 2-6, membrane), the baseline petscdeform is compared with.

    python runs/benchmarks/scipy_baseline.py [-size 257] [-steps 12] [-check_size 33]

1. Verification: the hanging sheet (options/fig1_two_pins.opts' scene) at
   check_size^2 for 20 steps, here and with petscdeform on 2 ranks; prints the
   largest nodal difference of every written frame.
2. Side by side at size^2 (default 257^2 = 66049 nodes), in one run: petscdeform
   on 2 ranks with the scene's default solver (GMRES + block Jacobi ILU(0)),
   per-step time from runs/benchmarks/bench_1m.py's worker (median of the steps
   after the first, setup and output excluded), then this baseline's per-step
   time (assemble K(r_t) + c I with scipy.sparse, pin rows, splu, three solves;
   median over the same steps); prints both and the ratio.  Both start from
   rest and take the same steps: the sheet's strain spreads from the pins, so
   K fills in and SuperLU's cost grows step by step (scipy drops the exact
   zeros of K at rest); petscdeform's cost does not depend on the state.

The baseline: with D1, D2 the forward differences as sparse matrices (rows
zeroed where undefined),
    G_ij = D_i r . D_j r,  alpha_ij = eta_ij (G_ij - G0_ij) where defined,
    K = sum_ij D_i^T diag(alpha_ij) D_j,   A = K + c I,
pinned rows replaced by c on the diagonal, G = F + c R + (mu/dt - gamma/2) V
with G = c R on pinned rows, A R_new = G by SuperLU, V_new = (R_new - R)/dt.
"""
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
PY = os.path.join(ROOT, ".venv", "bin", "python")
FIG1 = os.path.join(ROOT, "options", "fig1_two_pins.opts")
ENV = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
           OMPI_MCA_rmaps_base_oversubscribe="1")

# the Figure 1 scene (options/base.opts + options/fig1_two_pins.opts), h = 10
ETA = (0.3, 0.3, 0.3)
DT = 0.03
GRAVITY = (0.0, -9.8, 0.0)
MASS = 2e-4
DAMPING = 1e-4
H = 10.0


def scene_tokens(size, steps):
    """petscdeform options for the same scene at size^2 (h = 10: sheet (size-1) h wide)."""
    L = (size - 1) * H
    return ["-options_file", FIG1, "-da_grid_x", str(size), "-da_grid_y", str(size),
            "-sheet_size", f"{L:g},{L:g}", "-steps", str(steps)]


class Baseline:
    """The semi-implicit step on an M x N sheet in the xz plane, natural order k = n M + m."""

    def __init__(self, M, N, h1=H, h2=H, eta=ETA, mass=MASS, damping=DAMPING, dt=DT,
                 gravity=GRAVITY, pins=((0, -1), (-1, -1))):
        self.M, self.N, self.h1, self.h2 = M, N, h1, h2
        self.eta = eta
        self.mu, self.gamma, self.dt = mass, damping, dt
        n = M * N
        m_idx = np.tile(np.arange(M), N)
        n_idx = np.repeat(np.arange(N), M)
        self.def1 = (m_idx + 1 < M).astype(float)
        self.def2 = (n_idx + 1 < N).astype(float)
        self.def12 = self.def1 * self.def2
        # D1+ u = (u[m+1] - u[m]) / h1 where m + 1 < M, else the row is 0 (docs/model.md 2)
        d1 = sp.diags([-np.ones(M), np.ones(M - 1)], [0, 1], shape=(M, M), format="lil")
        d1[M - 1, :] = 0
        d2 = sp.diags([-np.ones(N), np.ones(N - 1)], [0, 1], shape=(N, N), format="lil")
        d2[N - 1, :] = 0
        self.D1 = (sp.kron(sp.identity(N), d1.tocsr()) / h1).tocsr()
        self.D2 = (sp.kron(d2.tocsr(), sp.identity(M)) / h2).tocsr()
        self.D1T = self.D1.T.tocsr()
        self.D2T = self.D2.T.tocsr()
        rest = np.zeros((n, 3))
        rest[:, 0] = m_idx * h1
        rest[:, 2] = n_idx * h2
        self.rest = rest
        self.G0 = self.metric(rest)
        self.pinned = np.zeros(n, bool)
        for i, j in pins:
            self.pinned[(j % N) * M + (i % M)] = True
        self.free = (~self.pinned).astype(float)
        self.R = rest.copy()
        self.V = np.zeros((n, 3))
        self.F = np.tile(mass * np.asarray(gravity, float), (n, 1))
        self.F[self.pinned] = 0.0

    def metric(self, R):
        a, b = self.D1 @ R, self.D2 @ R
        return (np.einsum("ij,ij->i", a, a) * self.def1, np.einsum("ij,ij->i", a, b) * self.def12,
                np.einsum("ij,ij->i", b, b) * self.def2)

    def matrix(self, R, c):
        """A_t = K(R) + c I with the pin rows (paper section 5.1), CSC for splu."""
        G = self.metric(R)
        a11, a12, a22 = (e * (g - g0) for e, g, g0 in zip(self.eta, G, self.G0))
        D1, D2, D1T, D2T = self.D1, self.D2, self.D1T, self.D2T
        K = (D1T @ sp.diags(a11) @ D1 + D1T @ sp.diags(a12) @ D2 + D2T @ sp.diags(a12) @ D1
             + D2T @ sp.diags(a22) @ D2)
        A = sp.diags(self.free) @ (K + c * sp.identity(K.shape[0])) + sp.diags(c * self.pinned)
        return A.tocsc()

    def step(self):
        dt, mu, gamma = self.dt, self.mu, self.gamma
        c = mu / dt ** 2 + gamma / (2 * dt)
        t0 = time.perf_counter()
        A = self.matrix(self.R, c)
        G = self.F + c * self.R + (mu / dt - 0.5 * gamma) * self.V
        G[self.pinned] = c * self.R[self.pinned]
        t1 = time.perf_counter()
        lu = spla.splu(A)
        t2 = time.perf_counter()
        Rn = lu.solve(G)                               # the three right-hand sides x, y, z
        t3 = time.perf_counter()
        Rn[self.pinned] = self.R[self.pinned]
        self.V = (Rn - self.R) / dt
        self.R = Rn
        return t3 - t0, (t1 - t0, t2 - t1, t3 - t2)

    def grid_positions(self):
        return self.R.reshape(self.N, self.M, 3)


def petscdeform_frames(size, steps, nranks, tmp, extra=()):
    import h5py
    out = os.path.join(tmp, f"check{size}.h5")
    cmd = ["mpiexec", "-n", str(nranks), PY, "-m", "petscdeform"] + scene_tokens(size, steps) + \
        ["-output", out, "-output_every", "1", "-quiet"] + list(extra)
    subprocess.run(cmd, check=True, env=ENV, cwd=tmp)
    with h5py.File(out, "r") as f:
        return f["position"][()], f["time"][()]


def verify(size, steps, tmp, extra=(), label="default solver, rtol 1e-10"):
    P, times = petscdeform_frames(size, steps, 2, tmp, extra)
    b = Baseline(size, size)
    L = float(np.linalg.norm(b.rest.max(0) - b.rest.min(0)))
    worst = 0.0
    print(f"verification: {size} x {size} hanging sheet, {steps} steps, petscdeform on 2 ranks "
          f"({label}) against this baseline (SuperLU)")
    for k in range(1, steps + 1):
        b.step()
        d = float(np.abs(P[k] - b.grid_positions()).max())
        worst = max(worst, d)
        if k in (1, 2, 5, 10, 20) or k == steps:
            print(f"  step {k:3d} t={times[k]:.3f}: max |R_petscdeform - R_scipy| = {d:.3g}")
    moved = float(np.abs(P[-1] - P[0]).max())
    print(f"  largest difference over all frames {worst:.3g}; the sheet moved up to {moved:.4g}; "
          f"bounding box {L:.4g} (relative {worst / L:.2g})")
    return worst, L


def petscdeform_step_time(size, steps, nranks, tmp):
    out = os.path.join(tmp, f"p{size}_{nranks}.json")
    cmd = ["mpiexec", "-n", str(nranks), PY, os.path.join(HERE, "bench_1m.py"), "-worker",
           "-bench_quick", "-json", out] + scene_tokens(size, steps)
    subprocess.run(cmd, check=True, env=ENV, stdout=subprocess.DEVNULL)
    with open(out) as f:
        return json.load(f)


def main(argv):
    opts = {"-size": 257, "-steps": 12, "-check_size": 33}
    for k in list(opts):
        if k in argv:
            opts[k] = int(argv[argv.index(k) + 1])
    size, steps = opts["-size"], opts["-steps"]
    print(f"machine: {os.cpu_count()} cores, load average " + " ".join(f"{x:.2f}" for x in os.getloadavg()))
    with tempfile.TemporaryDirectory() as tmp:
        verify(opts["-check_size"], 20, tmp, ["-solver", "mumps"], "MUMPS LU")
        verify(opts["-check_size"], 20, tmp)
        print(f"\nside by side at {size} x {size} = {size * size} nodes (Figure 1's scene, h = 10):")
        sys.stdout.flush()
        r = petscdeform_step_time(size, steps, 2, tmp)
    print(f"  petscdeform, 2 ranks, {r['solver']} (rtol {r['rtol']:g}): step {r['step_s'] * 1e3:.2f} ms "
          f"(median of steps 2..{r['steps']}: " + " ".join(f"{x * 1e3:.1f}" for x in r["steps_s"]) + " ms)")
    b = Baseline(size, size)
    times, parts = [], []
    for k in range(steps):
        t, p = b.step()
        times.append(t)
        parts.append(p)
    med = float(np.median(times[1:]))
    pa = np.median(np.array(parts[1:]), axis=0)
    print(f"  scipy baseline, 1 process: step {med * 1e3:.1f} ms (median of steps 2..{steps}: "
          + " ".join(f"{x * 1e3:.0f}" for x in times) + f" ms; assembly {pa[0] * 1e3:.0f}, splu "
          f"{pa[1] * 1e3:.0f}, 3 solves {pa[2] * 1e3:.0f})")
    print(f"  ratio scipy / petscdeform = {med / r['step_s']:.1f}  (target >= 10)")
    print("load average after: " + " ".join(f"{x:.2f}" for x in os.getloadavg()))


if __name__ == "__main__":
    main(sys.argv[1:])
