"""The report's sections on voltage tables: the learned one (iterative learning control) and
the optimal feedforward, read from ``results.json`` and the series files like every section."""

from __future__ import annotations

from studio.report import figures as F
from studio.report.document import Figure, Heading, Paragraph, Table, fmt
from studio.report.labels import label as _label, nm as _nm

__all__ = ["learning_section", "optimal_ff_section"]


def _certified(design: dict) -> str:
    """What the learning law's certificate was checked on."""
    c = design.get("certified_on")
    if not c:
        return "scenarios"
    return f"{c['n_scenarios']} design scenarios (the design model, {c['model']}, under its uncertainty)"


def learning_section(doc, results, series):
    """Iterative learning control (``results.json`` ``ilc``, :mod:`studio.flow.learning`)."""
    ilc = results["ilc"]
    d = ilc["design"]
    rms = ilc["rms_m_per_trial"]
    n = ilc["trials"]
    base = ("the table alone (no feedback)" if ilc["base"] == "ff" else
            f"the table under the tuned `{ilc['base']}`")
    doc.add(Heading(2, "Iterative learning control"))
    q = ("no Q filter" if d["q_cutoff"] is None else
         f"Q cutoff {fmt(d['q_cutoff'], 3)} of Nyquist ({fmt(d['q_cutoff_Hz'], 4)} Hz)")
    doc.add(Paragraph(
        f"A voltage table learned over {n} trials, {base}: every trial is the whole reference "
        f"from rest, on the truth in each of the {len(ilc['scenarios'])} scenarios (each learns "
        f"its own table, with fresh sensor noise every trial); the first table is the "
        f"{ilc['start']} model's.  The update is the norm-optimal learning filter of the design "
        f"model's lifted system with gain {fmt(d['gain'], 3)}, {q}, regularisation "
        f"{fmt(d['rho_rel'], 3)} of its squared norm and a {d['shift']}-sample shift; the "
        f"predicted contraction of the table error per trial is at most "
        f"{fmt(max(d['contraction']), 4)} over the {_certified(d)} (below 1: monotonic "
        f"convergence on each).  "
        f"Series of the last trial: `{ilc['timeseries']['nominal']}` and "
        f"`{ilc['timeseries']['worst']}`; learned tables: `{ilc['tables']}` and, as a wave-table "
        f"file for `studio codegen table --table`, `{ilc['table_file']}`."))
    w = ilc["worst_scenario"]
    first_worst = rms[0].index(max(rms[0]))
    over = ", ".join(f"{_label(k)} = {fmt(v, 6)}" for k, v in w["overrides"].items())
    doc.add(Table(("trial", "nominal RMS (nm)", "worst RMS (nm)", "worst scenario"), (
        ("0 (starting table)", _nm(rms[0][0]), _nm(max(rms[0])),
         str(first_worst) + (" (nominal)" if first_worst == 0 else "")),
        (f"{n} (last)", _nm(ilc["nominal_rms_m"]), _nm(ilc["worst_rms_m"]),
         f"{w['index']} ({over or 'nominal'})")),
        caption="RMS tracking error (true position) before and after learning",
        align=("l", "r", "r", "l")))
    if d.get("certified_on"):   # certified on the design scenarios, learned on the truth's
        rows = tuple((str(i) + (" (nominal)" if i == 0 else ""), _nm(rms[0][i]),
                      _nm(rms[-1][i])) for i in range(len(rms[0])))
        doc.add(Table(("scenario (truth)", "trial 0 RMS (nm)", f"trial {n} RMS (nm)"), rows,
                      align=("l", "r", "r")))
        doc.add(Paragraph("Contraction per design scenario (nominal first): " + ", ".join(
            fmt(c, 4) for c in d["contraction"]) + "."))
    else:
        rows = tuple((str(i) + (" (nominal)" if i == 0 else ""), _nm(rms[0][i]),
                      _nm(rms[-1][i]),
                      fmt(d["contraction"][i], 4) if i < len(d["contraction"]) else "-")
                     for i in range(len(rms[0])))
        doc.add(Table(("scenario", "trial 0 RMS (nm)", f"trial {n} RMS (nm)", "contraction"),
                      rows, align=("l", "r", "r", "r")))
    acc = ilc.get("accuracy") or {}
    if acc:
        per = acc.get("scenario_rms_dx_m") or [acc["rms_dx_m"]]
        off = [str(i) for i, v in enumerate(per) if v > acc["tolerance_m"]]
        doc.add(Paragraph(
            f"Simulation accuracy of the last trial: x deviates at most {_nm(max(per))} nm RMS "
            f"from {acc['reference']} at {acc['reference_substeps']} sub-steps "
            f"({acc['substeps']} sub-step(s) per period; tolerance {_nm(acc['tolerance_m'])} nm)"
            + (f", NOT within the tolerance in scenario(s) {', '.join(off)}" if off else "")
            + "."))
    guard = ilc.get("guard") or {}
    if guard.get("events"):
        doc.add(Paragraph(
            f"The trial-to-trial guard backed off {len(guard['events'])} time(s) (a scenario "
            f"whose measured error rose twice in a row above {fmt(guard['growth'])} x its best, "
            f"or at once above {fmt(guard['runaway'])} x: back to its best table, gain x "
            f"{fmt(guard['backoff'])}): " + "; ".join(
                f"trial {e['trial']}, scenario {e['scenario']}: {_nm(e['measured_rms_m'])} nm "
                f"against {_nm(e['best_rms_m'])} nm, gain {fmt(e['gain'], 3)}"
                for e in guard["events"][:12]) + "."))
    if "reachable_worst_rms_m" in ilc:
        m = ilc["reachable_from_sample"]
        doc.add(Paragraph(
            f"The first {m} samples are out of any command's reach (the computation delay and "
            f"the hold): the stage is still at rest there whatever the table, which alone gives "
            f"{_nm(ilc['causal_floor_rms_m'])} nm RMS over the horizon on this reference.  Over "
            f"the samples from {m} on, where learning acts, the last trial's worst RMS is "
            f"{_nm(ilc['reachable_worst_rms_m'])} nm (`ilc.reachable_rms_m_per_trial`)."))
    if ilc.get("bounded_steps"):
        lo, hi = ilc["voltage_range_V"]
        doc.add(Paragraph(
            f"{len(ilc['bounded_steps'])} updates (trial and scenario in "
            f"`ilc.bounded_steps`) would have taken a table out of the actuator's range "
            f"[{fmt(lo, 4)}, {fmt(hi, 4)}] V; each was solved within it (the norm-optimal step "
            f"as a box-constrained QP), so the tables learn to anticipate the clipped corners "
            f"instead of asking for a voltage the actuator cannot give."))
    labels = ["0 (nominal)"] + [str(i) for i in range(1, len(rms[0]))]
    doc.add(Figure("ilc_convergence", F.learning_convergence(
        rms, labels, "Iterative learning: RMS error per trial"),
        "RMS tracking error after every trial, one line per scenario (trial 0: the starting "
        "table), from `results.json` (`ilc.rms_m_per_trial`)."))
    tables = series[ilc["tables"]]
    ts = series[ilc["timeseries"]["nominal"]]
    doc.add(Figure("ilc_table", F.wave_table(tables["t_s"], tables["v0_V"], ts["r_m"],
                                             "Learned voltage table, nominal scenario"),
                   f"The nominal scenario's learned table (`{ilc['tables']}`, column `v0_V`) "
                   f"and the reference (`{ilc['timeseries']['nominal']}`)."))


def optimal_ff_section(doc, results, series):
    """The optimal feedforward (``results.json`` ``optimal_ff``, :mod:`studio.flow.optimal`)."""
    o = results["optimal_ff"]
    sv = o["solver"]
    doc.add(Heading(2, "Optimal feedforward"))
    doc.add(Paragraph(
        "The commanded voltage of every sample that minimises the RMS tracking error of the "
        "known reference on the design model (nominal scenario), within the DAC's and the "
        f"amplifier's limits and with the computation delay: IPOPT {sv['status']} after "
        f"{sv['iterations']} iterations ({sv['evaluations']} simulations, {sv['hessian']} "
        f"Hessian, {fmt(sv['wall_s'], 3)} s), predicted {_nm(sv['predicted_rms_m'])} nm RMS "
        f"from {_nm(sv['start_rms_m'])} nm at its start (the clipped inverse feedforward).  "
        f"Played open loop on the truth in every scenario with exact quantisers and sensor "
        f"noise: series `{o['timeseries']['nominal']}` and `{o['timeseries']['worst']}`, the "
        f"table as a wave-table file for `studio codegen table --table`: `{o['table_file']}`."))
    w = o["worst_scenario"]
    over = ", ".join(f"{_label(k)} = {fmt(v, 6)}" for k, v in w["overrides"].items())
    rows = tuple((str(i) + (" (nominal)" if i == 0 else ""), _nm(r), _nm(pp))
                 for i, (r, pp) in enumerate(zip(o["scenario_rms_m"], o["scenario_pp_m"])))
    doc.add(Table(("scenario", "RMS (nm)", "p-p (nm)"), rows, align=("l", "r", "r"),
                  caption=f"The nominal optimum in every scenario (worst: {w['index']}, "
                          f"{over or 'nominal'}; voltage range [{fmt(o['u_min_V'], 4)}, "
                          f"{fmt(o['u_max_V'], 4)}] V)"))
    ts = series[o["timeseries"]["nominal"]]
    doc.add(Figure("optimal-ff_table", F.wave_table(ts["t_s"], ts["u_V"], ts["r_m"],
                                                    "Optimal feedforward, nominal scenario"),
                   f"The voltage applied at the actuator (`{o['timeseries']['nominal']}`, "
                   "column `u_V`: the table delayed by the computation delay) and the "
                   "reference."))
    doc.add(Figure("optimal-ff_error", F.tracking_error(ts["t_s"], ts["r_m"] - ts["x_m"],
                                                        "optimal-ff: tracking error"),
                   "optimal-ff: tracking error r - x (true position), nominal scenario."))
