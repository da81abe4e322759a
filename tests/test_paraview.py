"""ParaView opens the XDMF sidecar: every frame's geometry is that frame of /position,
and its point data (velocity, stretch, energy_density) are that frame of their datasets.

`make setup` installs Debian's paraview and python3-paraview, and `make test`
sets PETSCDEFORM_REQUIRE_PARAVIEW=1, so there a missing pvpython is a failure;
a plain `pytest tests` elsewhere skips this test without pvpython.  pvpython
runs with --force-offscreen-rendering: no display is needed.  meshio's reader
is tested everywhere in test_runs.py.
"""
import json
import os
import shutil
import subprocess

import numpy as np
import pytest

from conftest import read_h5, run

PVPYTHON = shutil.which("pvpython")

SCRIPT = r"""
import json, sys
from paraview.simple import Xdmf3ReaderS
from paraview import servermanager as sm
from vtk.util.numpy_support import vtk_to_numpy
r = Xdmf3ReaderS(FileName=[sys.argv[1]])
times = list(r.TimestepValues)
frames = {}
fields = {}
for k in (0, len(times) // 2, len(times) - 1):
    r.UpdatePipeline(times[k])
    d = sm.Fetch(r)
    b = d if d.IsA("vtkDataSet") else d.GetBlock(0)
    frames[k] = vtk_to_numpy(b.GetPoints().GetData()).tolist()
    pd = b.GetPointData()
    fields[k] = {pd.GetArrayName(i): vtk_to_numpy(pd.GetArray(i)).tolist()
                 for i in range(pd.GetNumberOfArrays())}
    ncells = b.GetNumberOfCells()
print("RESULT" + json.dumps({"times": times, "frames": frames, "fields": fields, "cells": ncells}))
"""


def test_paraview_reads_every_frame(tmp_path):
    if PVPYTHON is None:
        if os.environ.get("PETSCDEFORM_REQUIRE_PARAVIEW"):
            pytest.fail("pvpython is not installed (make setup installs paraview python3-paraview)")
        pytest.skip("ParaView (pvpython) is not installed")
    out = tmp_path / "pv.h5"
    run(["-da_grid_x", 7, "-da_grid_y", 5, "-pin", "0,-1", "-sheet_plane", "xz", "-mass", 0.1,
         "-steps", 6, "-output", out], nranks=2)
    script = tmp_path / "pv_read.py"
    script.write_text(SCRIPT)
    proc = subprocess.run([PVPYTHON, "--force-offscreen-rendering", str(script), str(tmp_path / "pv.xmf")],
                          capture_output=True, text=True, timeout=300)
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT")]
    assert line, proc.stdout + proc.stderr
    res = json.loads(line[-1][len("RESULT"):])
    data = read_h5(out)
    T = len(data["time"])
    assert np.allclose(res["times"], data["time"])
    assert res["cells"] == 6 * 4
    for k, pts in res["frames"].items():
        want = data["position"][int(k)].reshape(-1, 3)
        assert np.allclose(np.array(pts), want, rtol=0, atol=1e-12), f"frame {k} of {T}"
    for k, arrays in res["fields"].items():
        assert sorted(arrays) == ["energy_density", "stretch", "velocity"], arrays.keys()
        assert np.array(arrays["velocity"]).shape == (35, 3)
        for name in ("velocity", "stretch", "energy_density"):
            want = data[name][int(k)].reshape(35, -1).squeeze()
            assert np.array_equal(np.array(arrays[name]), want), f"{name}, frame {k} of {T}"
    assert np.any(data["stretch"][-1] != 1.0) and np.any(data["energy_density"][-1] > 0.0)
