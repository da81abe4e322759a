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

AUTO = ("summary", "cases", "reference", "probe", "map", "runs")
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


def pct(v, d=2):
    """A distance / sheet size as a percentage."""
    x = _num(v)
    return "-" if math.isnan(x) else f"{100 * x:.{d}g}%"


def cell(r):
    if r is None:
        return "not run"
    o = r["outcome"]
    if o == "unavailable":
        return "n/a"
    if o in ("stopped", "error"):
        return f"**stopped**: {r['reason']}"
    st = _num(r["max_stretch"])
    txt = ("ok" if o == "completed" else
           f"adapted x{r['reductions']}, {_g(r.get('steps_ratio'), 2)}x steps") + f", stretch {_g(st)}"
    if int(_num(r.get("floor_steps")) or 0) > 0:
        txt += f", {int(_num(r['floor_steps']))} floor steps"
    if not math.isnan(_num(r.get("d_ref_rms_final"))):
        txt += f", d_ref {pct(r['d_ref_rms_max'])}"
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
                     r["outcome"], r["reason"] or "", r["steps"] or "-", r.get("floor_steps") or "-",
                     _g(r["t"]), _g(r["max_stretch"], 4),
                     _g(r["E_kin"], 4), _g(r["E_el"], 4), _g(r["E_total"], 4), _g(r["ke_tail"], 2),
                     _g(r["wall_loop"]), r["newton_its"] or "-", r["linear_its"] or "-"])
    return md_table(["case", "integrator", "-adapt", "outcome", "reason", "steps", "floor steps", "t", "max stretch",
                     "E_kin", "E_el", "E_kin+E_el", "ke_tail", "wall s", "Newton its", "linear its"], body)


def dist(r, prefix="d_ref"):
    """'rms a / b, centroid c / d': final / largest over the run, as % of the sheet size."""
    return (f"rms {pct(r.get(prefix + '_rms_final'))} / {pct(r.get(prefix + '_rms_max'))}, "
            f"centroid {pct(r.get(prefix + '_cen_final'))} / {pct(r.get(prefix + '_cen_max'))}")


def _ref_div(r):
    """dt / dt of the case's reference run (from the stored dt of the row's case)."""
    return _REF_DIV.get(r["case"], "?")


_REF_DIV = {}


def reference_table(rows, ref_rows):
    """Per case with a reference run: the reference's outcome and every run's distance
    to it (final / largest over the run's frames)."""
    by = {(r["case"], r["integrator"], str(r["adapt"])): r for r in rows}
    body = []
    for ref in ref_rows:
        c = ref["case"]

        def d(integ, a):
            r = by.get((c, integ, a))
            if r is None:
                return "not run"
            if not (r["outcome"] == "completed" or r["outcome"].startswith("adapted")):
                return "stopped"
            txt = dist(r)
            if int(_num(r["reductions"]) or 0):
                txt += f" ({r['reductions']} red, {_g(r.get('steps_ratio'), 2)}x)"
            if r.get("category") in ("blown", "diverging"):
                txt = f"**{r['category']}** {txt}"
            return txt
        ok = ref["outcome"] == "completed"
        check = "-"
        if ref.get("check_div"):
            check = (f"dt/{ref['check_div']}: " + (dist(ref, "check") if ref.get("check_outcome") == "completed"
                                                    else str(ref.get("check_outcome"))))
        rate = _num(ref.get("stretch_rate"))
        rate_txt = "-" if math.isnan(rate) else \
            f"{_g(rate)}/s at t = {_g(ref.get('t_stretch_rate'))}: dt/{_g(rate * _num(ref['dt']) * _num(ref['ref_div']) / ADAPT_MAX_CHANGE, 2)}"
        body.append([f"`{c}`", f"dt/{ref.get('ref_div', '?')} = {_g(ref['dt'], 3)}",
                     ("completed, stretch " + _g(ref["max_stretch"])) if ok else f"**stopped**: {ref['reason']}",
                     check, d("semi-implicit", "0"), d("semi-implicit", "1"), d("implicit", "0"), d("implicit", "1"),
                     rate_txt, _g(ref.get("wall_loop"))])
    return md_table(["case", "reference: semi-implicit at", "reference run", "its own error: a run at half its dt",
                     "semi-implicit", "semi-implicit -adapt", "implicit", "implicit -adapt",
                     "fastest stretching (reference): rate, when, dt the 0.1 rule needs", "reference wall s"], body)


ADAPT_MAX_CHANGE = 0.1    # = study.ADAPT_MAX_CHANGE, petscdeform's default


def probe_table(probe_rows):
    body = []
    for r in probe_rows:
        o = r["outcome"]
        body.append([f"`{r['case']}`", r["integrator"], f"dt/{round(_num(r['dt']) / _num(r['dt_min']))}",
                     o + (f": {r['reason']}" if r["reason"] else ""), r["reductions"], r.get("floor_steps") or "0",
                     r["steps"] or "-",
                     _g(r.get("steps_ratio"), 3), _g(r["max_stretch"], 4),
                     dist(r), _g(r["wall_loop"])])
    return md_table(["case", "integrator", "-dt_min", "outcome", "reductions", "floor steps", "steps", "x nominal",
                     "max stretch",
                     "distance to the reference (final / max over t)", "wall s"], body)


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


ACCURATE = 0.02     # an -adapt run that ends within this rms node distance / W of the reference


def summary(rows, map_rows, ref_rows=()):
    lines = []
    refs = {r["case"]: r for r in ref_rows}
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
    semi_ad = {r["case"]: r for r in rows if r["integrator"] == "semi-implicit" and str(r["adapt"]) == "1"}
    if semi_ad:
        failing = [r["case"] for r in semi_fixed if not sane(r)]
        ad = [semi_ad[c] for c in failing if c in semi_ad]
        rescued = [r for r in ad if ok_any(r)]
        blown = [r for r in ad if r["category"] in ("blown", "diverging")]
        stopped = [r for r in ad if r["category"] == "stopped"]
        imp_fx = {r["case"]: r for r in rows if r["integrator"] == "implicit" and str(r["adapt"]) == "0"}

        def wall_vs_imp(r):
            i = imp_fx.get(r["case"])
            return (f"; wall {_g(r['wall_loop'])} s, the implicit fixed-dt run {_g(i['wall_loop'])} s"
                    if i is not None and i["outcome"] == "completed" else "")

        def rate(r):
            ref = refs.get(r["case"])
            x = _num(ref.get("stretch_rate")) if ref else float("nan")
            if math.isnan(x):
                return ""
            need = x * _num(ref["dt"]) * _num(ref["ref_div"]) / ADAPT_MAX_CHANGE
            if need <= 1:
                return (f"; the reference stretches an edge at up to {_g(x)}/s, which the 0.1 rule passes at dt: "
                        f"the rejected changes are the instability's")
            return (f"; the reference stretches an edge at up to {_g(x)}/s (t = {_g(ref['t_stretch_rate'])}), "
                    f"so the 0.1 rule needs dt/{_g(need, 2)} there, the study's -dt_min is dt/{r_div(r)}")

        def floor(r):
            n = int(_num(r.get("floor_steps")) or 0)
            return f", {n} steps accepted at -dt_min beyond the 0.1 change" if n else ""

        def r_div(r):
            return _g(_num(r["dt"]) / _num(r["dt_min"]), 3)
        accurate = [r for r in rescued if _num(r.get("d_ref_rms_final")) <= ACCURATE]
        off = [r for r in rescued if r not in accurate]
        lines.append(
            f"**Cases, semi-implicit with -adapt**: of the {len(failing)} that fail at fixed dt, "
            f"completed bounded (below 90% of -max_stretch and within {DIVERGING:g}x the implicit run's stretch) "
            f"{len(rescued)}: " + (", ".join(
                f"`{r['case']}` ({r['reductions']} reductions, {r['steps']} steps = {_g(r.get('steps_ratio'), 2)}x"
                f"{floor(r)}{wall_vs_imp(r)}; distance to the dt/{_ref_div(r)} reference: {dist(r)})" for r in rescued)
                or "none") +
            f"; blown or diverging {len(blown)}" + (": " + ", ".join(
                f"`{r['case']}` (stretch {_g(r['max_stretch'])})" for r in blown) if blown else "") +
            f"; stopped {len(stopped)}" + (": " + ", ".join(
                f"`{r['case']}` ({r['reason']}{rate(r)})" for r in stopped) if stopped else "") + ".")
        if rescued:
            lines.append(
                f"**Accuracy of those completed with -adapt**: {len(accurate)} of {len(rescued)} end within "
                f"{100 * ACCURATE:g}% of the sheet size (rms node distance) of the reference" +
                ("; not: " + ", ".join(f"`{r['case']}` (rms {pct(r.get('d_ref_rms_final'))} at the end, max "
                                        f"stretch {_g(r['max_stretch'])} against the reference's "
                                        f"{_g(refs[r['case']]['max_stretch']) if r['case'] in refs else '-'}, "
                                        f"E_kin+E_el {_g(r['E_total'])} against "
                                        f"{_g(refs[r['case']]['E_total']) if r['case'] in refs else '-'})"
                                        for r in off) if off else "") + ".")
        for integ in ("semi-implicit", "implicit"):
            fx = {r["case"]: r for r in rows if r["integrator"] == integ and str(r["adapt"]) == "0"}
            extra = [r for r in rows if r["integrator"] == integ and str(r["adapt"]) == "1"
                     and fx.get(r["case"]) is not None and fx[r["case"]]["outcome"] == "completed"
                     and int(_num(r["reductions"]) or 0) > 0]
            n_ok = sum(1 for r in fx.values() if r["outcome"] == "completed")
            lines.append(
                f"**Cases, {integ}, -adapt where the fixed-dt run completes**: {len(extra)} of {n_ok} reduce dt"
                + (" (the stretch-change rule rejects steps the fixed-dt run accepts): " + ", ".join(
                    f"`{r['case']}` ({r['reductions']} reductions, {_g(r.get('steps_ratio'), 2)}x steps, "
                    f"wall {_g(_num(r['wall_loop']) / _num(fx[r['case']]['wall_loop']), 2)}x the fixed run's"
                    + (f"; distance to the reference: {dist(r)}, the fixed run's: {dist(fx[r['case']])}"
                       if not math.isnan(_num(r.get('d_ref_rms_max'))) else "")
                    + ")" + ("" if r["category"] != "stopped" else " **stopped**") for r in extra)
                   if extra else "") + ".")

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
    # the map with -adapt
    fx = {k: r for k, r in ((map_key(r), r) for r in map_rows if r["integrator"] == "semi-implicit"
                            and str(r["adapt"]) == "0")}
    ad = {map_key(r): r for r in map_rows if r["integrator"] == "semi-implicit" and str(r["adapt"]) == "1"}
    if fx and ad:
        failing = [k for k, r in fx.items() if not sane(r) and k in ad]
        rec = [ad[k] for k in failing if ok_any(ad[k])]
        blown = [ad[k] for k in failing if ad[k]["category"] in ("blown", "diverging")]
        stopped = [ad[k] for k in failing if ad[k]["category"] == "stopped"]
        d = [_num(r.get("d_imp_rms_final")) for r in rec if not math.isnan(_num(r.get("d_imp_rms_final")))]
        dc = [_num(r.get("d_imp_cen_final")) for r in rec if not math.isnan(_num(r.get("d_imp_cen_final")))]
        red = [int(_num(r["reductions"])) for r in rec]
        ratio = [_num(r.get("steps_ratio")) for r in rec]
        extra = [ad[k] for k, r in fx.items() if r["outcome"] == "completed" and k in ad
                 and int(_num(ad[k]["reductions"]) or 0) > 0]
        lines.append(
            f"**Map, semi-implicit with -adapt**: of the {len(failing)} points that fail at fixed dt, "
            f"{len(rec)} complete bounded" +
            (f" ({min(red)}-{max(red)} reductions, {min(ratio):.2g}-{max(ratio):.2g}x the nominal steps; final "
             f"state's rms node distance to the implicit fixed-dt run's final state {pct(statistics.median(d))} "
             f"median, {pct(max(d))} max, centroid distance {pct(statistics.median(dc))} median, {pct(max(dc))} max, "
             f"of the sheet size)" if rec and d else "") +
            f", {len(blown)} blown or diverging, {len(stopped)} stopped" +
            (": " + ", ".join(f"S {_g(r['S'])} load {_g(r['load'])} ({r['reason']})" for r in stopped)
             if stopped else "") +
            f". Where the fixed-dt run completes, -adapt reduces dt at {len(extra)} of "
            f"{sum(r['outcome'] == 'completed' for r in fx.values())} points" +
            (" (" + ", ".join(f"S {_g(r['S'])} load {_g(r['load'])}: {r['reductions']}" for r in extra) + ")"
             if extra else "") + ".")
    ifx = {map_key(r): r for r in map_rows if r["integrator"] == "implicit" and str(r["adapt"]) == "0"}
    iad = {map_key(r): r for r in map_rows if r["integrator"] == "implicit" and str(r["adapt"]) == "1"}
    if ifx and iad:
        done = [k for k, r in ifx.items() if r["outcome"] == "completed" and k in iad]
        lost = [iad[k] for k in done if iad[k]["category"] == "stopped"]
        red = [iad[k] for k in done if int(_num(iad[k]["reductions"]) or 0) > 0 and iad[k] not in lost]
        lines.append(
            f"**Map, implicit with -adapt**: where the implicit fixed-dt run completes ({len(done)} points), "
            f"-adapt completes with reduced dt at {len(red)}" +
            (f" ({min(int(_num(r['reductions'])) for r in red)}-{max(int(_num(r['reductions'])) for r in red)} "
             f"reductions, {min(_num(r['steps_ratio']) for r in red):.2g}-"
             f"{max(_num(r['steps_ratio']) for r in red):.2g}x the steps)" if red else "") +
            f" and stops at {len(lost)}" +
            (": " + ", ".join(f"S {_g(r['S'])} load {_g(r['load'])} ({r['reason']})" for r in lost) if lost else "")
            + ".")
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


def write_report(path, rows, map_rows, cases, command=None, timing=None, version=None, ref_rows=(),
                 probe_rows=()):
    categorize(rows, case_key)
    categorize(map_rows, map_key)
    _REF_DIV.clear()
    _REF_DIV.update({r["case"]: r.get("ref_div", "?") for r in ref_rows})
    text = open(path).read() if os.path.exists(path) else SKELETON
    blocks = {
        "summary": summary(rows, map_rows, ref_rows),
        "cases": cases_table(rows, cases) + "\n\nCell: outcome, max edge stretch over the accepted steps; "
                 "`settled`: ke_tail < 1e-2; **blown**: completed with a stretch above "
                 f"{BLOWN:g} = 90% of -max_stretch 100 (a blown-up state that dt halving held just below the bound); "
                 f"**diverging**: semi-implicit, completed, but its max stretch is more than {DIVERGING:g}x the "
                 "implicit run's (a growing or saturated instability that the end time cut off); "
                 "adapted xk, n x steps: k dt reductions, n times the nominal number of steps; floor steps: steps "
                 "accepted at -dt_min although an edge's stretch changed by more than -adapt_max_change; "
                 "d_ref: the largest "
                 "rms node distance to the case's reference run (semi-implicit at a small fixed dt) over the run, "
                 "% of the sheet size.",
        "reference": (reference_table(rows, ref_rows) + "\n\nCell: distance to the reference run as % of the "
                      "sheet size, at the final time / the largest over the run's frames (the reference "
                      "interpolated to each frame's time): rms = root mean square of the node distances "
                      "|R - R_ref|, centroid = distance of the centroids; red: dt reductions, x: steps over "
                      "the nominal number."
                      if ref_rows else "(no reference runs)"),
        "probe": probe_table(probe_rows) if probe_rows else "(no -adapt run stopped at the study's -dt_min)",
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
