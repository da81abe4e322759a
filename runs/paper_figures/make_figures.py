"""Regenerate the committed paper figures: `make figures` (or run this file).

Runs each scene's options file on 2 ranks with the scene's default solver and
renders its last frame (and, for Figure 1, an early frame) to PNG here;
Figure 5 (a sheet on a sphere, analytic and as a point cloud) is fig5.py.  The
HDF5/XDMF results go to runs/paper_figures/out/ (not committed).
"""
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
PY = sys.executable

FIGURES = [
    # (options file, pictures: (frame, png name, title))
    ("fig1_two_pins", [(20, "fig1_two_pins_t3.png", "Figure 1: two fixed points, t = 3"),
                       (-1, "fig1_two_pins.png", "Figure 1: two fixed points, t = 18")]),
    ("fig2_cylinder_open", [(40, "fig2_cylinder_open_t6.png", "Figure 2: open seam, one fixed point, t = 6"),
                            (-1, "fig2_cylinder_open.png", "Figure 2: open seam, one fixed point, t = 12")]),
    ("fig3_sphere_unrolling", [(40, "fig3_sphere_unrolling_t6.png", "Figure 3: sphere, open seam, t = 6"),
                               (-1, "fig3_sphere_unrolling.png", "Figure 3: sphere, open seam, t = 12")]),
    ("fig4_cylinder_welded", [(40, "fig4_cylinder_welded_t6.png", "Figure 4: welded seam, two fixed points, t = 6"),
                              (-1, "fig4_cylinder_welded.png", "Figure 4: welded seam, two fixed points, t = 12")]),
    ("fig6_plate", [(12, "fig6_plate_t1.8.png", "Figure 6: one fixed point, beta = 12000, t = 1.8"),
                    (-1, "fig6_plate.png", "Figure 6: one fixed point, beta = 12000, t = 9")]),
]


def main():
    out = os.path.join(HERE, "out")
    os.makedirs(out, exist_ok=True)
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")
    for name, pictures in FIGURES:
        h5 = os.path.join(out, name + ".h5")
        cmd = ["mpiexec", "-n", "2", PY, "-m", "petscdeform", "-options_file",
               os.path.join("options", name + ".opts"), "-output", h5]
        print(" ".join(cmd), flush=True)
        subprocess.run(cmd, cwd=ROOT, env=env, check=True)
        for frame, png, title in pictures:
            subprocess.run([PY, "-m", "petscdeform.render", h5, "-frame", str(frame), "-title", title,
                            "-o", os.path.join(HERE, png)], cwd=ROOT, check=True)
            print("wrote", os.path.join(HERE, png), flush=True)
    subprocess.run([PY, os.path.join(HERE, "seam_gap.py")], cwd=ROOT, env=env, check=True)
    # Figure 5 draws its obstacle too and compares the analytic and point-cloud runs
    subprocess.run([PY, os.path.join(HERE, "fig5.py")], cwd=ROOT, env=env, check=True)


if __name__ == "__main__":
    main()
