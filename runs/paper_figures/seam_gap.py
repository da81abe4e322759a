"""Open against welded seams, measured: the seam gap over time.

Runs the Figure 2 scene (a cylinder hanging from one pin on its seam) twice on
2 ranks, once with `-seam open` and once with `-seam welded`, and records the
seam gap: the largest distance, over the rows n, between the nodes on either
side of the seam (m = 0 and m = M-1).  For the open seam they are the two
copies of the seam column and start coincident; for the welded seam they are
neighbours across the seam and start one edge h1 apart.  Writes
seam_gap.png and prints the figures quoted in README.md.
"""
import os
import subprocess
import sys

import h5py
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))


def gap(path):
    with h5py.File(path, "r") as f:
        r = f["position"][()]
        t = f["time"][()]
        h1 = float(f.attrs["h"][0])
    g = np.linalg.norm(r[:, :, 0, :] - r[:, :, -1, :], axis=-1).max(axis=1)
    return t, g, h1


def main():
    out = os.path.join(HERE, "out")
    os.makedirs(out, exist_ok=True)
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")
    curves = {}
    for seam in ("open", "welded"):
        h5 = os.path.join(out, f"seam_{seam}.h5")
        subprocess.run(["mpiexec", "-n", "2", sys.executable, "-m", "petscdeform", "-options_file",
                        "options/fig2_cylinder_open.opts", "-seam", seam, "-output_every", "1",
                        "-output", h5, "-quiet"], cwd=ROOT, env=env, check=True)
        curves[seam] = gap(h5)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.4, 4))
    for seam, (t, g, h1) in curves.items():
        ax.plot(t, g / h1, label=f"{seam} seam")
        i = int(np.argmax(g))
        print(f"{seam:6s}: gap/h1 at t=0 {g[0] / h1:.3g}, max {g.max() / h1:.3g} at t={t[i]:.3g}, "
              f"final {g[-1] / h1:.3g} (h1 = {h1:.4g})")
    ax.set_xlabel("t")
    ax.set_ylabel("seam gap / h1")
    ax.set_title("Figure 2 scene: seam gap, open against welded")
    ax.legend()
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(os.path.join(HERE, "seam_gap.png"), dpi=110)
    print("wrote", os.path.join(HERE, "seam_gap.png"))


if __name__ == "__main__":
    main()
