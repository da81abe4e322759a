# petscdeform: two commands, `make demo` and `make test`.  Each installs what is
# missing (Debian packages, the .venv, the editable install) and is idempotent:
# a second run only checks, in about a second.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
NP ?= 2
APT_PACKAGES := python3-petsc4py python3-mpi4py python3-h5py-mpi python3-meshio \
                python3-scipy python3-matplotlib python3-pytest python3-venv \
                python3-setuptools python3-pil openmpi-bin paraview python3-paraview
# Open MPI refuses to run as root without these (CI and the dev machines run as root)
export OMPI_ALLOW_RUN_AS_ROOT := 1
export OMPI_ALLOW_RUN_AS_ROOT_CONFIRM := 1
# oversubscription is harmless for tests on 2-core machines
export OMPI_MCA_rmaps_base_oversubscribe := 1
# OpenMP-threaded libraries (SuperLU_DIST, OpenBLAS) spin on shared cores
export OMP_NUM_THREADS := 1
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
MPIEXEC := mpiexec -n $(NP)

.PHONY: apt setup demo test test-serial test-mpi figures clean help
help:
	@echo "make demo   - set up, then run paper Figure 1 on $(NP) ranks into runs/demo/"
	@echo "make test   - set up, then run the tests serially and under mpiexec -n 2"
	@echo "make setup  - only install what is missing"

setup: apt $(VENV)/.installed

# checked every time (dpkg-query is cheap): a machine can be new while the tree is not
apt:
	@missing=$$(for p in $(APT_PACKAGES); do dpkg-query -W -f='$${Status}\n' $$p 2>/dev/null | grep -q 'install ok installed' || echo $$p; done); \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages: $$missing"; \
	  $(SUDO) apt-get update -qq && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq $$missing; \
	fi

$(VENV)/.installed: setup.py petscdeform/__init__.py
	@[ -x $(PY) ] || /usr/bin/python3 -m venv --system-site-packages $(VENV)
	@$(PY) -m pip install -q --no-deps --no-build-isolation -e . >/dev/null
	@$(PY) -c "import petscdeform._petsc as p; P = p.init([]); print('petscdeform: PETSc', '.'.join(map(str, P.Sys.getVersion())), 'from', p.discover_petsc_dir())"
	@touch $@

demo: setup
	@mkdir -p runs/demo
	cd runs/demo && $(MPIEXEC) ../../$(PY) -m petscdeform -options_file ../../options/fig1_two_pins.opts -output fig1_two_pins.h5
	$(PY) -m petscdeform.render runs/demo/fig1_two_pins.h5 -o runs/demo/fig1_two_pins.png
	$(PY) -m petscdeform.render runs/demo/fig1_two_pins.h5 -animate -o runs/demo/fig1_two_pins.gif
	@echo "demo: runs/demo/fig1_two_pins.h5 (.xmf for ParaView) runs/demo/fig1_two_pins.png and .gif"

# the serial suite (tests/, not tests/mpi: see tests/conftest.py), then the
# collective in-process tests of tests/mpi once, on $(NP) ranks; each run lists
# its 15 slowest tests.  `make test` runs both even if the first fails; its
# status is the worse of the two.  ParaView is installed above, so its test
# must run (a missing pvpython fails it instead of skipping it).
SERIAL_TESTS = PETSCDEFORM_REQUIRE_PARAVIEW=1 $(PY) -m pytest -q --durations=15 tests
MPI_TESTS = $(MPIEXEC) $(PY) tests/mpi/run.py -q --durations=15

test: setup
	@status=0; \
	echo '$(SERIAL_TESTS)'; $(SERIAL_TESTS) || status=$$?; \
	echo '$(MPI_TESTS)'; $(MPI_TESTS) || status=$$?; \
	exit $$status

test-serial: setup
	$(SERIAL_TESTS)

test-mpi: setup
	$(MPI_TESTS)

figures: setup
	$(PY) runs/paper_figures/make_figures.py

clean:
	rm -rf $(VENV) *.egg-info runs/demo
