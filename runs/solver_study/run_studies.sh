#!/bin/bash
# Regenerate the committed solver studies (from anywhere):
#     bash runs/solver_study/run_studies.sh [scene ...]   (default: all five scenes)
# Each: all 11 presets x both integrators x 4 dt, 3 repeats (wall_s is the median),
# (hanging_sheet_129: semi-implicit only, dt 0.004, 0.002, 0.001, one repeat),
# reference MUMPS at dt_ref = 0.00375/8, on NP ranks (default 1; NP=2 for parallel).
# Why 1 rank by default: on the shared 2-core machine these studies were made on
# (load average 6-8 from other jobs), a 2-rank run of the 21 x 21 sheet spends its
# time waiting for the other rank to be scheduled: MUMPS took 30 ms/step on 2 ranks
# against 2.9 ms/step on 1, so 2-rank timings would rank MPI latency, not solvers.
# OMP_NUM_THREADS=1: SuperLU_DIST (and BLAS) otherwise start OpenMP threads that
# spin on the busy cores: SuperLU_DIST was 25-40x slower without it.
set -e
cd "$(dirname "$0")/../.."
export OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1 OMPI_MCA_rmaps_base_oversubscribe=1
export OMP_NUM_THREADS=1
NP=${NP:-1}
PY=.venv/bin/python
DTS=0.03,0.015,0.0075,0.00375
ALL=mumps,superlu_dist,petsc_lu,umfpack,cholmod,mumps_cholesky,gmres_ilu,gmres_asm,cg_jacobi,cg_gamg,cg_hypre
for s in ${@:-hanging_sheet plate drape cylinder hanging_sheet_129}; do
  echo "== $s ($NP rank(s))"
  if [ $s = hanging_sheet_129 ]; then
    # 129 x 129: smaller dt (stability at h = 1.56), semi-implicit only, one repeat (run time)
    dts=0.004,0.002,0.001; integrators=semi-implicit; repeats=1
  else
    dts=$DTS; integrators=semi-implicit,implicit; repeats=3
  fi
  mpiexec -n $NP $PY -m petscdeform.study -options_file runs/solver_study/$s.opts -study_dt $dts \
      -study_solvers $ALL -study_integrators $integrators -study_repeats $repeats \
      -study_output runs/solver_study/$s
done
