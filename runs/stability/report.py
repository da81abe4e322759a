"""The generated parts of runs/stability/report.md (from results.csv and map_results.csv).

report.md is prose written by hand around blocks

    <!-- AUTO:name BEGIN -->  ...  <!-- AUTO:name END -->

that this module rewrites on every run of study.py: `summary` (the measured answers),
`cases` (one line per case, the four runs side by side), `runs` (every run), `map`
(the semi-implicit threshold per load).  A report.md without the markers gets them
appended.
"""
import math
import os
import re
import statistics

AUTO = ("summary", "cases", "map", "runs")
BLOWN_FRACTION = 0.9   # = study.BLOWN_FRACTION: a completed run at >= 90% of its -max_stretch is blown
BLOWN = 90.0           # that is, of the default -max_stretch 100
SETTLED = 1e-2


def _num(v):
    try:
        x = float(v)
    except (TypeError, ValueError):
        return float("nan")
    return x


def _g(v, d=3):
    x = _num(v)
    if math.isnan(x):
        return "-"
    return f"{x:.{d}g}"


DIVERGING = 1.5    # a semi-implicit run whose max stretch exceeds this multiple of the
#                    implicit one's (same scene, fixed dt, completed bounded) is diverging


def category(r, ref=None):
    """settled | bounded | adapted | diverging | blown | stopped | unavailable.
    ref: the implicit fixed-dt run of the same scene, for the semi-implicit cross-check."""
    out = r["outcome"]
    if out == "unavailable":
        return "unavailable"
    if out in ("stopped", "error"):
        return "stopped"
    st = _num(r["max_stretch"])
    bound = _num(r.get("max_stretch_bound"))
    if st >= BLOWN_FRACTION * (100.0 if math.isnan(bound) else bound):
        return "blown"
    if ref is not None and r["integrator"] == "semi-implicit" and category(ref) in ("settled", "bounded") \
            and st > DIVERGING * _num(ref["max_stretch"]):
        return "diverging"
    if out.startswith("adapted"):
        return "adapted"
    kt = _num(r.get("ke_tail"))
    if not math.isnan(kt) and kt < SETTLED:
        return "settled"
    return "bounded"


def categorize(rows, key):
    """Set row['category'] for every row, cross-checking semi-implicit rows against the
    implicit fixed-dt row with the same key."""
    ref = {key(r): r for r in rows if r["integrator"] == "implicit" and str(r["adapt"]) == "0"}
    for r in rows:
        r["category"] = category(r, ref.get(key(r)))
    return rows


def case_key(r):
    return r["case"]


def map_key(r):
    return (f"{_num(r['S']):g}", f"{_num(r['load']):g}")


def sane(r):
    """Completed at fixed dt (no reductions), bounded and not diverging."""
    return r.get("category", category(r)) in ("settled", "bounded")


def ok_any(r):
    return r.get("category", category(r)) in ("settled", "bounded", "adapted")


def cell(r):
    if r is None:
        return "not run"
    o = r["outcome"]
    if o == "unavailable":
        return "n/a"
    if o in ("stopped", "error"):
        return f"**stopped**: {r['reason']}"
    st = _num(r["max_stretch"])
    txt = ("ok" if o == "completed" else f"adapted x{r['reductions']}") + f", stretch {_g(st)}"
    cat = r.get("category", category(r))
    if cat == "blown":
        txt = f"**blown** ({txt})"
    elif cat == "diverging":
        txt = f"**diverging** ({txt})"
    elif cat == "settled":
        txt += ", settled"
    return txt


def md_table(header, rows):
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(out)


def cases_table(rows, cases):
    by = {(r["case"], r["integrator"], str(r["adapt"])): r for r in rows}
    body = []
    for c in cases:
        if not any(k[0] == c.name for k in by):
            continue
        body.append([f"`{c.name}`", c.what, _g(c.S), _g(c.load)] +
                    [cell(by.get((c.name, i, a))) for i in ("semi-implicit", "implicit") for a in ("0", "1")])
    return md_table(["case", "what", "S", "load", "semi-implicit", "semi-implicit -adapt",
                     "implicit", "implicit -adapt"], body)


def runs_table(rows):
    body = []
    for r in rows:
        body.append([f"`{r['case']}`", r["integrator"], "yes" if str(r["adapt"]) == "1" else "no",
                     r["outcome"], r["reason"] or "", r["steps"] or "-", _g(r["t"]), _g(r["max_stretch"], 4),
                     _g(r["E_kin"], 4), _g(r["E_el"], 4), _g(r["E_total"], 4), _g(r["ke_tail"], 2),
                     _g(r["wall_loop"]), r["newton_its"] or "-", r["linear_its"] or "-"])
    return md_table(["case", "integrator", "-adapt", "outcome", "reason", "steps", "t", "max stretch",
                     "E_kin", "E_el", "E_kin+E_el", "ke_tail", "wall s", "Newton its", "linear its"], body)


def threshold_by_load(map_rows, integrator="semi-implicit"):
    """{load: (largest S that fails, smallest S that completes bounded)} for fixed-dt runs."""
    out = {}
    fixed = [r for r in map_rows if r["integrator"] == integrator and str(r["adapt"]) == "0"
             and r["outcome"] != "unavailable"]
    for L in sorted({_num(r["load"]) for r in fixed}):
        pts = sorted((_num(r["S"]), sane(r)) for r in fixed if _num(r["load"]) == L)
        bad = [S for S, good in pts if not good]
        good = [S for S, good in pts if good]
        out[L] = (max(bad) if bad else None, min(good) if good else None,
                  min((S for S in good if not bad or S > max(bad)), default=None))
    return out


def map_table(map_rows):
    th = threshold_by_load(map_rows)
    body = []
    for L, (worst_bad, first_good, stable_above) in th.items():
        body.append([_g(L), _g(worst_bad) if worst_bad is not None else "none",
                     _g(stable_above) if stable_above is not None else "none"])
    return md_table(["load = mu g W/eta", "largest S that fails (semi-implicit, fixed dt)",
                     "bounded at every S >= (tried)"], body)


def cost_pairs(rows, key):
    """Pairs (semi, implicit) of fixed-dt runs of the same scene that both completed bounded."""
    by = {}
    for r in rows:
        if str(r["adapt"]) != "0":
            continue
        by.setdefault(key(r), {})[r["integrator"]] = r
    return [(d["semi-implicit"], d["implicit"]) for d in by.values()
            if "semi-implicit" in d and "implicit" in d and sane(d["semi-implicit"]) and sane(d["implicit"])]


def summary(rows, map_rows):
    lines = []
    # 1. the semi-implicit scheme's failure
    th = threshold_by_load(map_rows)
    if th:
        parts = []
        for L, (bad, _, above) in th.items():
            parts.append(f"load {_g(L)}: fails up to S = {_g(bad) if bad is not None else '-'}, "
                         f"bounded from S = {_g(above) if above is not None else '(none tried)'}")
        lines.append("**Semi-implicit threshold (map, fixed dt)**: " + "; ".join(parts) + ".")
    semi_fixed = [r for r in rows if r["integrator"] == "semi-implicit" and str(r["adapt"]) == "0"]
    if semi_fixed:
        nbad = sum(not sane(r) for r in semi_fixed)
        lines.append(f"**Cases, semi-implicit, fixed dt**: {len(semi_fixed) - nbad} of {len(semi_fixed)} "
                     f"completed bounded; failed, blown or diverging: " +
                     ", ".join(f"`{r['case']}` (S {_g(r['S'])})" for r in semi_fixed if not sane(r)) + ".")
    semi_ad = [r for r in rows if r["integrator"] == "semi-implicit" and str(r["adapt"]) == "1"]
    if semi_ad:
        rescued = [r for r in semi_ad if r["category"] == "adapted"]
        blown = [r for r in semi_ad if r["category"] in ("blown", "diverging")]
        lines.append(f"**Cases, semi-implicit with -adapt**: of the {sum(not sane(r) for r in semi_fixed)} "
                     "that fail at fixed dt, rescued to a bounded run (below 90% of -max_stretch and within "
                     f"{DIVERGING:g}x the implicit run's stretch) {len(rescued)}: " + (", ".join(f"`{r['case']}` ({r['reductions']} "
                     f"reductions, {r['steps']} steps)" for r in rescued) or "none") +
                     f"; completed but blown (held just below -max_stretch) or diverging {len(blown)}: " +
                     (", ".join(f"`{r['case']}` (stretch {_g(r['max_stretch'])})" for r in blown) or "none") + ".")
    # 2. the implicit integrator
    imp = [r for r in rows if r["integrator"] == "implicit"]
    imp_map = [r for r in map_rows if r["integrator"] == "implicit"]
    if imp and all(r["outcome"] == "unavailable" for r in imp):
        lines.append("**Implicit**: not available in this petscdeform (petscdeform/newton.py had not landed "
                     "when these results were made); its rows are marked n/a.")
    elif imp:
        for label, rs in (("cases", imp), ("map", imp_map)):
            if not rs:
                continue
            fixed = [r for r in rs if str(r["adapt"]) == "0"]
            n_sane = sum(sane(r) for r in fixed)
            n_settled = sum(sane(r) and _num(r.get("ke_tail")) < SETTLED for r in fixed)
            bad = [r for r in fixed if not sane(r)]
            ad = {(r.get("case"), r["S"], r["load"]): r for r in rs if str(r["adapt"]) == "1"}
            bad_txt = ", ".join(
                f"`{r['case']}`: {r['outcome']} {r['reason']}".strip() +
                (f" -> with -adapt: {cell(ad.get((r.get('case'), r['S'], r['load'])))}"
                 if ad.get((r.get('case'), r['S'], r['load'])) else "") for r in bad)
            lines.append(f"**Implicit ({label}, fixed dt)**: {n_sane} of {len(fixed)} completed bounded, "
                         f"{n_settled} of them settled (ke_tail < {SETTLED:g})" +
                         (f"; not bounded: {bad_txt}" if bad else "") + ".")
    # 3. cost where both work
    for label, rs, key in (("cases", rows, lambda r: r["case"]), ("map", map_rows, lambda r: (r["S"], r["load"]))):
        pairs = cost_pairs(rs, key)
        if not pairs:
            continue
        wall = [_num(i["wall_per_step"]) / _num(s["wall_per_step"]) for s, i in pairs
                if _num(s["wall_per_step"]) > 0]
        lin_s = [_num(s["linear_per_step"]) for s, _ in pairs]
        lin_i = [_num(i["linear_per_step"]) for _, i in pairs]
        newt = [_num(i["newton_per_step"]) for _, i in pairs]
        lines.append(
            f"**Cost where both complete bounded ({label}, {len(pairs)} scenes, fixed dt)**: wall time per step "
            f"implicit / semi-implicit median {statistics.median(wall):.3g} (range {min(wall):.3g}-{max(wall):.3g}); "
            f"linear iterations per step: semi-implicit median {statistics.median(lin_s):.3g} (3 solves), implicit "
            f"median {statistics.median(lin_i):.3g}; Newton iterations per step median "
            f"{statistics.median(newt):.3g} (max {max(newt):.3g}).")
    return "\n\n".join("- " + l for l in lines) if lines else "(no results yet)"


SKELETON = """# Stiff and extreme cases: stability of the semi-implicit and implicit integrators

Generated sections are rewritten by `runs/stability/study.py`; the rest is prose.

## Measured answers

<!-- AUTO:summary BEGIN -->
<!-- AUTO:summary END -->

## The stability map

![stability map](stability_map.png)

<!-- AUTO:map BEGIN -->
<!-- AUTO:map END -->

## The cases

<!-- AUTO:cases BEGIN -->
<!-- AUTO:cases END -->

## Every run

<!-- AUTO:runs BEGIN -->
<!-- AUTO:runs END -->
"""


def write_report(path, rows, map_rows, cases, command=None, timing=None, version=None):
    categorize(rows, case_key)
    categorize(map_rows, map_key)
    text = open(path).read() if os.path.exists(path) else SKELETON
    blocks = {
        "summary": summary(rows, map_rows),
        "cases": cases_table(rows, cases) + "\n\nCell: outcome, max edge stretch over the accepted steps; "
                 "`settled`: ke_tail < 1e-2; **blown**: completed with a stretch above "
                 f"{BLOWN:g} = 90% of -max_stretch 100 (a blown-up state that dt halving held just below the bound); "
                 f"**diverging**: semi-implicit, completed, but its max stretch is more than {DIVERGING:g}x the "
                 "implicit run's (a growing or saturated instability that the end time cut off).",
        "map": map_table(map_rows) if map_rows else "(map not run)",
        "runs": runs_table(rows),
    }
    if command:
        extra = ""
        if timing:
            extra = f" in {timing[0] + timing[1]:.0f} s (cases {timing[0]:.0f} s, map {timing[1]:.0f} s) on {timing[2]} rank(s)"
        if version:
            extra += f", petscdeform {version}"
        blocks["summary"] = f"Last run: `{command}`{extra}.\n\n" + blocks["summary"]
    else:
        m = re.search(r"<!-- AUTO:summary BEGIN -->\n(Last run: [^\n]*\n)", text)
        if m:
            blocks["summary"] = m.group(1) + "\n" + blocks["summary"]
    for name in AUTO:
        begin, end = f"<!-- AUTO:{name} BEGIN -->", f"<!-- AUTO:{name} END -->"
        if begin not in text:
            text += f"\n{begin}\n{end}\n"
        pre, rest = text.split(begin, 1)
        _, post = rest.split(end, 1)
        text = f"{pre}{begin}\n{blocks[name]}\n{end}{post}"
    with open(path, "w") as f:
        f.write(text)
    return path
