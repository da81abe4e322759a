"""What the implicit SNES step's cost policies cost in accuracy (issue 14): 40 steps of
tests/test_implicit_cost.py's two sheets (the benchmark scene at 33^2, S = 148, and the
stiff h = 1/20 sheet, S = 0.093), in-process on 1 rank, with

  reuse       the defaults: Jacobian kept across steps, Krylov stopped at 0.1 x atol
  fresh       -implicit_jacobian fresh
  fresh_rtol  -implicit_jacobian fresh -ksp_atol 0 (the Krylov solve to rtol only: before)
  fresh_ew    the same with -snes_ksp_ew (Eisenstat-Walker linear tolerances)
  tight       fresh, Newton to 1e-12 of |F_0|, Krylov rtol 1e-12

and prints the Newton and Krylov iterations and each final state's largest nodal
distance from the tight one over the sheet's size.

    .venv/bin/python runs/benchmarks/tolerance_policy.py      (about 30 s)
"""
import os
import sys
import tempfile
import pathlib

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(HERE)), "tests"))

import numpy as np  # noqa: E402

import test_implicit_cost as T  # noqa: E402  (its scenes; conftest initialises PETSc)

TIGHT = ["-implicit_jacobian", "fresh", "-snes_rtol", "1e-12", "-snes_atol", "1e-300", "-ksp_rtol", "1e-12",
         "-ksp_atol", "1e-300"]
RUNS = (("reuse", []), ("fresh", ["-implicit_jacobian", "fresh"]),
        ("fresh_rtol", ["-implicit_jacobian", "fresh", "-ksp_atol", "0"]),
        ("fresh_ew", ["-implicit_jacobian", "fresh", "-ksp_atol", "0", "-snes_ksp_ew"]), ("tight", TIGHT))


def main():
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="tolpolicy_"))
    for scene, tag in ((T.BENCH, "benchmark sheet 33^2"), (T.STIFF, "stiff sheet h = 1/20")):
        P = {}
        for name, extra in RUNS:
            seen = {}
            st, P[name] = T.final(tmp, f"{len(P)}{name}", extra, lambda sim: seen.update(i=sim.integrator), scene)
            i = seen["i"]
            print(f"{tag:22s} {name:10s}: {T.STEPS} steps, {st.newton_its} Newton, {st.linear_its} Krylov, "
                  f"Jacobian built {i.jacobian_builds}, kept {i.jacobian_reuses}")
        size = np.ptp(P["tight"].reshape(-1, 3), axis=0).max()
        for name, _ in RUNS[:-1]:
            print(f"{tag:22s} {name:10s}: max |R - R_tight| / size = {np.abs(P[name] - P['tight']).max() / size:.2g}")


if __name__ == "__main__":
    main()
