"""Grid refinement: error against the grid spacing h at a small fixed dt, on the
nodes that coarse and fine grids share.

    [mpiexec -n 2] .venv/bin/python runs/solver_study/refinement.py [-quick]

dt is the same on every grid of a case, so the differences between grids are
spatial errors (the time error is common to all grids to leading order).  A coarse
grid's nodes are every 2nd node of the next finer one; at every output time t > 0:
  e(h) = max over shared nodes |r_h - r_{h/2}| / L   (and the RMS), successive grids
  E(h) = the same against the finest grid
with L the rest shape's bounding-box diagonal.  The observed order is
log2(e(h)/e(h/2)) per pair and the least-squares slope of log e against log h.

Cases (membrane, eta = 0.3, no gravity unless said):
  torus      welded torus R,r = 1,0.3 (periodic both ways: no boundary, no pins),
             released from -initial_scale 1.1 (stretched 10%, so in tension), mu = 0.1,
             dt = 0.001, T = 0.25 s; M x N = 2^k x 2^(k-2), k = 5..9.  A smooth solution:
             this is the scheme's asymptotic spatial order.  (Later, once part of the
             torus goes into compression, a membrane without bending wrinkles at the
             grid scale and refinement stops converging: the continuum problem is
             ill-posed there.)
  torus_eta12_0  the same with eta_12 = 0: only the 11 and 22 terms, whose
             differences are centred (D1-(alpha11 D1+ r)); separates their order
             from that of the cross terms alpha12 = eta12 (D1+ r . D2+ r - G0_12),
             which use the one-sided triangle (m,n), (m+1,n), (m,n+1).
  curtain    Figure 1's sheet and material (200 x 200, xz plane, mu = 2e-4,
             gamma = 1e-4, gravity) pinned along its whole far edge n = N-1, T = 2 s,
             dt = 0.002 (S = mu h^2/(eta dt^2) >= 400), M = N = 2^k + 1, k = 3..7.
             At rest a membrane has no tension, and the pinned edge holds still while
             the rest accelerates: a kink travels in from the edge, so this case
             shows the pre-asymptotic behaviour of a practical pinned scene.  (Point
             pins, as in Figure 1, are singular in the continuum limit; and k = 8
             needs a -pin list longer than the 1023 characters PETSc's option
             strings hold.)

Writes runs/solver_study/refinement/{results.csv, refinement.png, README.md} and
prints the table.  In-process through petscdeform.app.run_case.
"""
import csv
import math
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, ROOT)

from petscdeform import _petsc  # noqa: E402

PETSc = _petsc.init([sys.argv[0]])
from petscdeform.app import run_case  # noqa: E402
from petscdeform.study import bbox_diagonal, observed_order, read_frames  # noqa: E402

QUICK = "-quick" in sys.argv
SOLVER = "gmres_ilu"
OUT = os.path.join(HERE, "refinement" + ("_quick" if QUICK else ""))


def torus_tokens(eta):
    def tokens(k, path, case):
        M, N = 2 ** k, 2 ** (k - 2)
        return ["-scene", "torus", "-da_grid_x", str(M), "-da_grid_y", str(N), "-torus_radii", "1,0.3",
                "-eta", eta, "-xi", "0", "-mass", "0.1", "-gravity", "0,0,0", "-initial_scale", "1.1"] + \
            common(case, path)
    return tokens


def curtain_tokens(k, path, case):
    M = 2 ** k + 1
    pins = ",".join(f"{i},-1" for i in range(M))
    return ["-options_file", os.path.join(ROOT, "options", "base.opts"), "-da_grid_x", str(M),
            "-da_grid_y", str(M), "-sheet_size", "200,200", "-sheet_plane", "xz", "-mass", "2e-4",
            "-damping", "1e-4", "-pin", pins] + common(case, path)


def common(case, path):
    return ["-dt", repr(case["dt"]), "-steps", str(int(round(case["T"] / case["dt"]))),
            "-output_every", str(int(round(case["T"] / 10 / case["dt"]))), "-solver", SOLVER,
            "-output", path, "-quiet"]


CASES = {
    "torus": dict(tokens=torus_tokens("0.3"), ks=range(5, 8 if QUICK else 10), dt=0.001, T=0.25,
                  h=lambda k: 2 * math.pi / 2 ** k, label="torus, eta = 0.3"),
    "torus_eta12_0": dict(tokens=torus_tokens("0.3,0,0.3"), ks=range(5, 8 if QUICK else 10), dt=0.001,
                          T=0.25, h=lambda k: 2 * math.pi / 2 ** k, label="torus, eta_12 = 0"),
    "curtain": dict(tokens=curtain_tokens, ks=range(3, 6 if QUICK else 8), dt=0.002, T=2.0,
                    h=lambda k: 200.0 / 2 ** k, label="pinned-edge curtain (sheet)"),
}


def main():
    comm = PETSc.COMM_WORLD.tompi4py()
    rank = comm.Get_rank()
    if rank == 0:
        os.makedirs(os.path.join(OUT, "runs"), exist_ok=True)
        with open(os.path.join(OUT, "runs", ".gitignore"), "w") as f:
            f.write("# refinement.py's HDF5 outputs: regenerated, not committed\n*\n!.gitignore\n")
    comm.Barrier()
    results = {}
    for name, case in CASES.items():
        runs = []
        for k in case["ks"]:
            path = os.path.join(OUT, "runs", f"{name}_k{k}.h5")
            stats = run_case(PETSc, case["tokens"](k, path, case))
            if rank == 0:
                print(f"[refinement] {name} k = {k}: {stats.status}, {stats.steps} steps, wall "
                      f"{stats.wall_loop:.3g} s, max stretch {stats.max_stretch:.4g}", flush=True)
            if stats.status != "ok":
                raise SystemExit(f"refinement: {name} k = {k} failed: {stats.status}")
            runs.append((k, path, stats))
        results[name] = runs
    if rank != 0:
        return

    rows, summary = [], {}
    for name, runs in results.items():
        case = CASES[name]
        data = {k: read_frames(path) for k, path, _ in runs}
        kf = runs[-1][0]
        L = bbox_diagonal(data[kf][2])

        def shared(k, kfine):
            return data[kfine][1][1:, ::2 ** (kfine - k), ::2 ** (kfine - k)]

        case_rows = []
        for k, _, stats in runs:
            t, P, _ = data[k]
            assert np.allclose(t, data[kf][0], rtol=0, atol=1e-9)
            P = P[1:]                                  # frame 0 is the rest shape on every grid
            r = dict(case=name, k=k, M=P.shape[2], N=P.shape[1], h=case["h"](k), steps=stats.steps,
                     wall_s=stats.wall_loop, max_stretch=stats.max_stretch)
            for key, kk in (("E", kf), ("e", k + 1)):
                if kk in data and kk != k:
                    d = np.linalg.norm(P - shared(k, kk), axis=-1)
                    r[key + "_max"], r[key + "_rms"] = float(d.max()) / L, float(np.sqrt(np.mean(d * d))) / L
                else:
                    r[key + "_max"] = r[key + "_rms"] = float("nan")
            case_rows.append(r)
        succ = [r for r in case_rows if math.isfinite(r["e_max"])]
        for a, b in zip(succ, succ[1:]):
            b["p_max"] = math.log2(a["e_max"] / b["e_max"])
            b["p_rms"] = math.log2(a["e_rms"] / b["e_rms"])
        fit = {key: observed_order([r["h"] for r in succ], [r[key] for r in succ])[0]
               for key in ("e_max", "e_rms")}
        summary[name] = dict(fit=fit, last=succ[-1] if len(succ) > 1 else None, L=L, rows=case_rows)
        rows += case_rows

    cols = ["case", "k", "M", "N", "h", "steps", "wall_s", "max_stretch", "e_max", "e_rms", "p_max", "p_rms",
            "E_max", "E_rms"]
    with open(os.path.join(OUT, "results.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in rows:
            w.writerow([r[c] if isinstance(r.get(c), (int, str)) else
                        ("" if c not in r or not math.isfinite(r[c]) else f"{r[c]:.6g}") for c in cols])

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(CASES), figsize=(5 * len(CASES), 4.4))
    for ax, (name, s) in zip(axes, summary.items()):
        succ = [r for r in s["rows"] if math.isfinite(r["e_max"])]
        hs = np.array([r["h"] for r in succ])
        ax.loglog(hs, [r["e_max"] for r in succ], "o-", label=f"max, fit p = {s['fit']['e_max']:.2f}")
        ax.loglog(hs, [r["e_rms"] for r in succ], "s-", label=f"RMS, fit p = {s['fit']['e_rms']:.2f}")
        for p, style in ((1, ":"), (2, "-.")):
            ax.loglog(hs, succ[-1]["e_max"] * (hs / hs[-1]) ** p, style, color="0.55", lw=1, label=f"h^{p}")
        ax.set_xlabel("grid spacing h")
        ax.set_ylabel("|r_h - r_h/2| / L on shared nodes")
        c = CASES[name]
        ax.set_title(f"{c['label']}\ndt = {c['dt']}, T = {c['T']} s", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(os.path.join(OUT, "refinement.png"), dpi=110)
    plt.close(fig)

    lines = ["# Grid refinement", "",
             f"`mpiexec -n {comm.Get_size()} .venv/bin/python runs/solver_study/refinement.py"
             f"{' -quick' if QUICK else ''}`; the cases and the error definitions are in the script's "
             f"docstring.  Solver `{SOLVER}` (rtol 1e-10); e = successive grids, E = against the finest; "
             "both over all 10 output times t > 0, relative to the bounding-box diagonal L.", "",
             "![refinement](refinement.png)", ""]
    for name, s in summary.items():
        c = CASES[name]
        lines += [f"## {name}: {c['label']} (dt = {c['dt']}, T = {c['T']} s, L = {s['L']:.4g})", "",
                  "| grid | h | steps | wall_s | max stretch | e_max | e_rms | order (max) | order (RMS) | "
                  "E_max (vs finest) |", "|---|---|---|---|---|---|---|---|---|---|"]
        for r in s["rows"]:
            f = lambda key: f"{r[key]:.3e}" if math.isfinite(r.get(key, float("nan"))) else ""  # noqa: E731
            g = lambda key: f"{r[key]:.2f}" if key in r else ""  # noqa: E731
            lines.append(f"| {r['M']} x {r['N']} | {r['h']:.4g} | {r['steps']} | {r['wall_s']:.3g} | "
                         f"{r['max_stretch']:.4g} | {f('e_max')} | {f('e_rms')} | {g('p_max')} | {g('p_rms')} | "
                         f"{f('E_max')} |")
        lines += ["", f"Least-squares order over all pairs: {s['fit']['e_max']:.2f} (max), "
                  f"{s['fit']['e_rms']:.2f} (RMS); finest pair: "
                  + (f"{s['last']['p_max']:.2f} (max), {s['last']['p_rms']:.2f} (RMS)." if s["last"] else "n/a."),
                  ""]
    with open(os.path.join(OUT, "README.md"), "w") as f:
        f.write("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
