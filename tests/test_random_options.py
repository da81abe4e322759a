"""Random option sets: whatever a user types, the program either runs (and
reports 'ok' or 'failed: ...') or refuses the input with one clear line.

A table of options with valid, invalid and extreme values is drawn from with a
FIXED seed: one set for every invalid or extreme entry (that value plus 0-3
valid entries, so that it is the value the program meets), then RANDOM_SETS
sets of 1-4 entries of any kind (mostly valid), each layered on a 9 x 7 sheet
with -steps 3.  In-process (run_case), every set must

* return RunStats (status 'ok' or 'failed: ...') or raise InputError with a
  one-line message: any other exception (a traceback for the user) fails the
  test, naming the option set;
* raise InputError if it holds an INVALID value (a value the documentation
  refuses whatever the other options are): such a set must not run; where that
  value is the set's only bad one, the message must name its option;
* stay within MEMORY_GROWTH of peak memory (the process runs each case under an
  RLIMIT_DATA cap of MEMORY_CAP more than it has, so an input that makes the
  program allocate without bound ends there, not in the machine's OOM killer).

Six of the sets (END_TO_END) also run as the real program, four on 1 rank and
two on 2 ranks: exit 0, 2 or 3, and never a traceback.

Reproduce a set by hand: `python -m petscdeform TOKENS -output x.h5` with the
tokens its failure names (they include the 9 x 7 base).
"""
import os
import random
import resource
import subprocess
import traceback
from contextlib import contextmanager

import pytest

from conftest import FIG1, OPTIONS_DIR, ROOT, names_option, run_inprocess
from petscdeform.errors import InputError
from petscdeform.timestep.loop import RunStats
from runner import run_program

SEED = 20240611
RANDOM_SETS = 30
BASE = {"-da_grid_x": "9", "-da_grid_y": "7", "-steps": "3"}
MESH = os.path.join(OPTIONS_DIR, "data", "fig5_sphere.ply")
GiB = 1 << 30
MiB = 1 << 20
MEMORY_CAP = 1 * GiB            # RLIMIT_DATA above the process's data size, per case
MEMORY_GROWTH = 512 * MiB       # allowed growth of the peak RSS during one case (these cases need < 50 MB)

VALID, COMBO, INVALID, EXTREME = "valid", "combo", "invalid", "extreme"


def _is_name(token):
    """An option name, not a negative number ('-1', '-inf')."""
    if not token.startswith("-") or len(token) < 2:
        return False
    try:
        float(token.split(",")[0])
        return False
    except ValueError:
        return True


def _entries():
    """[(tokens, kind, keys)]: `keys` are the option names an entry decides (two
    entries sharing a key are never drawn together).  A VALID entry runs with
    any other valid one; a COMBO one is valid alone but refused in some
    combinations (CG with pin rows); an INVALID one is refused whatever else is
    drawn with it (scene-specific options come with their -scene, -snes_type
    with -integrator implicit, ...); an EXTREME one is accepted by the
    documented checks (finite, in range) but pushes the numerics: it may run,
    fail or be refused, but never crash."""
    out = []

    def add(name, valid=(), invalid=(), extreme=(), keys=(), combo=()):
        for kind, values in ((VALID, valid), (COMBO, combo), (INVALID, invalid), (EXTREME, extreme)):
            for v in values:
                tokens = list(v) if isinstance(v, (list, tuple)) else [name, v]
                names = {t for t in tokens if _is_name(t)}
                out.append((tokens, kind, frozenset(names | {name} | set(keys))))

    add("-scene", ["cylinder", "sphere", "torus"], ["blob", ""])
    add("-da_grid_x", ["3", "5", "12"], ["2", "-1", "x", "1.5", "", "100000000"])
    add("-da_grid_y", ["3", "9"], ["0", "y", "1e3"])
    add("-da_refine", ["0", "1"], ["-1", "x"])
    # sheet-only options: with the default scene (a sheet), so they block -scene
    add("-sheet_size", ["2,1"], ["1", "1,2,3", "0,1", "-1,1", "a,b", "inf,1"], ["1e-320,1"], keys=["-scene"])
    add("-sheet_plane", ["xz"], ["yz", ""], keys=["-scene"])
    add("-seam", invalid=[["-seam", "open"], ["-scene", "cylinder", "-seam", "glued"]], keys=["-scene"])
    add("-cylinder_radius", [["-scene", "cylinder", "-cylinder_radius", "2"]],
        [["-scene", "cylinder", "-cylinder_radius", "0"]])
    add("-sphere_radius", invalid=[["-scene", "sphere", "-sphere_radius", "-1"]])
    add("-torus_radii", [["-scene", "torus", "-torus_radii", "2,0.5"]],
        [["-scene", "torus", "-torus_radii", "1,1"], ["-scene", "torus", "-torus_radii", "1"]])
    add("-origin", ["1,2,3"], ["1,2", "nan,0,0"])
    add("-initial_scale", ["1.1"], ["0", "-1", "nan"], ["1e-320", "1e300"])
    add("-initial_velocity", ["0,0,-1"], ["1,1", "x,0,0", "-inf,0,0"])
    add("-eta", ["0.3,0.2,0.4", "1"], ["0.3,0.4", "1,2,3,4", "nan", ""], ["1e-320", "-1"])
    add("-xi", ["1", "0.5,0.2,0.3"], ["-1", "1,2"])
    add("-beta", ["5", "0"], ["-5", "x", "inf"])
    add("-mass", ["0.5"], ["0", "-1", "nan", "-inf"], ["1e-320", "1e300"])
    add("-damping", ["0.1"], ["-0.1", "inf"], ["1e300"])
    add("-gravity", ["0,0,-9.8", "0,0,0"], ["0,-9.8", "0,-9.8,0,0", "a,b,c", "1e400,0,0"])
    add("-pin", ["0,0", "0,-1,-1,-1", "none"], ["0,1,2", "a,b", "100,100", ""])
    add("-constraint_method", ["symmetric", "celniker"], ["glue"])
    add("-integrator", ["implicit", "semi-implicit"], ["leapfrog", ""])
    add("-snes_type", [["-integrator", "implicit", "-snes_type", "newtontr"]],
        [["-integrator", "implicit", "-snes_type", "bogus"]])
    add("-ksp_type", ["gmres"], ["bogus"], combo=["cg"])           # CG is refused with the paper's pin rows
    add("-pc_type", ["jacobi", "none"], ["bogus"])
    add("-solver", ["mumps", "umfpack"], ["bogus", ""], combo=["cg_jacobi"])
    add("-dt", ["0.01", "0.05"], ["0", "-0.1", "nan", "inf", "-inf", "x", ""], ["1e-320", "1e-200"])
    add("-steps", ["0", "1", "5"], ["-5", "x", "1.5", ""])
    add("-t_final", ["0.09", "0"], ["-1", "nan"])
    add("-output_every", ["2"], ["0", "-1", "x"])
    add("-dt_min", invalid=["1", "0", "-1"])
    add("-max_stretch", ["3"], ["1", "0.5", "x"])
    add("-adapt", [["-adapt"], ["-adapt", "-dt_min", "0.001"]],
        [["-adapt", "-adapt_max_change", "0"]], keys=["-dt_min"])
    add("-monitor", [["-monitor"]])
    add("-obstacle",
        [["-obstacle", "sphere", "-obstacle_center", "0.5,0.5,-1"],
         ["-obstacle", "plane", "-obstacle_point", "0,-1,0"],
         ["-obstacle", "points", "-obstacle_file", MESH, "-obstacle_delta", "0.1"],
         ["-obstacle", "plane", "-obstacle_point", "0,-0.1,0", "-adapt_contact"]],
        ["cube", ["-obstacle", "points", "-obstacle_file", "/nonexistent"], ["-obstacle", "points"],
         ["-obstacle", "sphere", "-obstacle_radius", "0"], ["-obstacle", "plane", "-obstacle_normal", "0,0,0"],
         ["-obstacle", "sphere", "-obstacle_epsilon", "-1"]],
        [["-obstacle", "sphere", "-obstacle_epsilon", "1e-320"]], keys=["-adapt_contact"])
    add("-adapt_contact", combo=[["-adapt_contact"]])        # refused without an obstacle
    add("-restart", invalid=["/nonexistent/r.h5"])
    add("-options_file", [FIG1], ["/nonexistent.opts"])
    return out


ENTRIES = _entries()


def _draw():
    """The option sets, drawn with SEED: one per invalid or extreme entry (with
    0-3 valid entries), then RANDOM_SETS sets of 1-4 entries of any kind (each
    valid with probability 0.7)."""
    rng = random.Random(SEED)

    def companions(chosen, count, kinds=None):
        keys = set().union(*(e[2] for e in chosen))
        for _ in range(count):
            # random sets: mostly valid entries, so that many of them run
            want = kinds or ((VALID, COMBO) if rng.random() < 0.7 else (INVALID, EXTREME))
            free = [e for e in ENTRIES if not (e[2] & keys) and e[1] in want]
            if not free:
                break
            e = rng.choice(free)
            chosen.append(e)
            keys |= e[2]
        rng.shuffle(chosen)
        return chosen

    # valid companions only: the value under test is the set's only bad one
    sets = [companions([e], rng.randint(0, 3), (VALID,)) for e in ENTRIES if e[1] in (INVALID, EXTREME)]
    first_random = len(sets)
    sets += [companions([], rng.randint(1, 4)) for _ in range(RANDOM_SETS)]
    return sets, first_random


SETS, FIRST_RANDOM = _draw()


def tokens_of(entries):
    """The case's tokens: an -options_file entry first (the options after it
    override what it sets, as on a command line), then BASE (less what the set
    decides; -t_final replaces -steps), then the set's other entries."""
    files = [t for e in entries if e[0][0] == "-options_file" for t in e[0]]
    mine = [t for e in entries if e[0][0] != "-options_file" for t in e[0]]
    decided = set().union(*(e[2] for e in entries)) if entries else set()
    if "-t_final" in decided:
        decided.add("-steps")
    base = [t for k, v in BASE.items() if k not in decided for t in (k, v)]
    return files + base + mine


def show(tokens):
    return " ".join(repr(t) if t == "" or " " in t else t for t in tokens)


def _status_kb(field):
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    return 0


def _reset_peak():
    """Reset this process's peak RSS (VmHWM) where Linux allows it."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


@contextmanager
def memory_guard():
    """Cap the data size at MEMORY_CAP above the current one; yield a callable
    that returns the growth of the peak RSS (bytes) since entry."""
    soft, hard = resource.getrlimit(resource.RLIMIT_DATA)
    cap = _status_kb("VmData") * 1024 + MEMORY_CAP
    if hard != resource.RLIM_INFINITY:
        cap = min(cap, hard)
    rss0 = _status_kb("VmRSS") * 1024
    if _reset_peak():
        def growth():
            return _status_kb("VmHWM") * 1024 - rss0
    else:
        peak0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024

        def growth():
            return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - peak0
    resource.setrlimit(resource.RLIMIT_DATA, (cap, hard))
    try:
        yield growth
    finally:
        resource.setrlimit(resource.RLIMIT_DATA, (soft, hard))


def test_the_draw_covers_the_table():
    """The fixed draw holds every invalid and extreme entry, the problem values
    the issue names among them, and sets of 1 to 4 entries."""
    drawn = {tuple(e[0]) for s in SETS for e in s}
    for tokens, kind, _ in ENTRIES:
        if kind in (INVALID, EXTREME):
            assert tuple(tokens) in drawn
    for must in (("-ksp_type", "bogus"), ("-pc_type", "bogus"), ("-integrator", "implicit", "-snes_type", "bogus"),
                 ("-da_refine", "-1"), ("-da_refine", "x"), ("-da_grid_x", "100000000"), ("-dt", "1e-320"),
                 ("-solver", "bogus"), ("-obstacle", "points", "-obstacle_file", "/nonexistent")):
        assert must in drawn, must
    assert {len(s) for s in SETS} == {1, 2, 3, 4}
    assert len(SETS) >= 60


@pytest.mark.parametrize("index", range(len(SETS)), ids=[f"set{i:03d}" for i in range(len(SETS))])
def test_random_option_set_in_process(in_tmp, index):
    entries = SETS[index]
    tokens = tokens_of(entries)
    invalid = [show(e[0]) for e in entries if e[1] == INVALID]
    where = f"option set {index}: {show(tokens)}"
    with memory_guard() as growth:
        try:
            result = run_inprocess(tokens, output=in_tmp / "out.h5")
        except InputError as exc:
            result = exc
        except BaseException as exc:            # a crash the user would see as a traceback
            frames = traceback.extract_tb(exc.__traceback__)
            own = [f for f in frames if f.filename.startswith(os.path.join(ROOT, "petscdeform") + os.sep)]
            frame = (own or frames)[-1]               # the program's own line that raised (or called)
            at = f"{os.path.relpath(frame.filename, ROOT)}:{frame.lineno} in {frame.name}"
            pytest.fail(f"{where}\n  raised {type(exc).__module__}.{type(exc).__name__} at {at}: "
                        f"{str(exc).strip()[:800]}", pytrace=False)
        grown = growth()
    if isinstance(result, InputError):
        msg = str(result)
        assert msg and "\n" not in msg, f"{where}\n  InputError is not one line: {msg!r}"
        if invalid and index < FIRST_RANDOM:      # the set's only bad value is the one refused
            named = {k for e in entries if e[1] == INVALID for k in e[2]}
            assert any(names_option(msg, k) for k in named), \
                f"{where}\n  refused without naming {' or '.join(sorted(named))}: {msg}"
    else:
        assert isinstance(result, RunStats), f"{where}\n  returned {result!r}"
        assert result.status == "ok" or result.status.startswith("failed: "), f"{where}\n  status {result.status!r}"
        assert not invalid, f"{where}\n  ran ({result.status}) although {', '.join(invalid)} is invalid"
    assert grown <= MEMORY_GROWTH, (f"{where}\n  the peak memory grew by {grown / GiB:.2f} GiB "
                                    f"(ended with {type(result).__name__}: {str(getattr(result, 'status', result))[:300]})")


def _end_to_end():
    """Six sets for the real program: the first set holding each of three values
    that reach PETSc or the numerics (not only config.py), then the first three
    of the random sets, the last two of those on 2 ranks."""
    picked = []
    for want in (("-ksp_type", "bogus"), ("-da_refine", "-1"), ("-dt", "1e-320")):
        picked.append(next(i for i, s in enumerate(SETS) if any(tuple(e[0]) == want for e in s)))
    picked += [FIRST_RANDOM, FIRST_RANDOM + 1, FIRST_RANDOM + 2]
    return [(i, 2 if k >= 4 else 1) for k, i in enumerate(picked)]


END_TO_END = _end_to_end()


@pytest.mark.parametrize("index,nranks", END_TO_END, ids=[f"set{i:03d}-{n}rank" for i, n in END_TO_END])
def test_random_option_set_end_to_end(tmp_path, index, nranks):
    tokens = tokens_of(SETS[index]) + ["-output", "out.h5"]
    where = f"option set {index} on {nranks} rank(s): {show(tokens)}"
    try:
        proc = run_program(tokens, nranks=nranks, cwd=tmp_path, timeout=120, max_data=4 * GiB)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{where}\n  did not end within 120 s", pytrace=False)
    assert proc.returncode in (0, 2, 3), f"{where}\n  exit {proc.returncode}, stderr:\n{proc.stderr[-2000:]}"
    assert "Traceback" not in proc.stderr + proc.stdout, f"{where}\n  stderr:\n{proc.stderr[-2000:]}"
