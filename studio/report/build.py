"""The report of a design-flow run as a :class:`~studio.report.document.Document`.

:func:`build_document` reads only ``results.json`` (the ``results`` dict) and the columns of the
series files the report holds (``timeseries/*.parquet``, ``identification/*.parquet``), never the
live objects of the run, so the same function would rebuild the report from a report directory.
"""

from __future__ import annotations

from studio.report import figures as F
from studio.report.document import (Bullets, Code, Document, Figure, Heading, Paragraph, Table,
                                    fmt)
from studio.report.labels import label as _label, nm as _nm, um as _um
from studio.report.learning_sections import learning_section as _learning
from studio.report.learning_sections import optimal_ff_section as _optimal_ff
from studio.report.manifest import portable_path

#: thesis figures the per-controller plots correspond to (Chapter 4)
THESIS_FIGURES = "Fig. 39-52"


def build_document(problem, options, results: dict, series: dict) -> Document:
    """Every section of the report.

    Parameters
    ----------
    problem : studio.problem.Problem
        The problem (for its file name and the command that regenerates the report).
    options : studio.flow.FlowOptions
        The flow settings used.
    results : dict
        The run's ``results.json``.
    series : dict
        Series file (relative to the report, e.g. ``timeseries/ff.parquet``) -> columns
        (name -> array, SI units).

    Returns
    -------
    Document
    """
    doc = Document(title=f"piezo-studio report: {results['problem']['name']}")
    _summary(doc, problem, results)
    _problem(doc, results)
    _identification(doc, results, series)
    _controllers(doc, results, series)
    _not_designed(doc, results)
    if results.get("ilc") is not None:
        _learning(doc, results, series)
    if results.get("optimal_ff") is not None:
        _optimal_ff(doc, results, series)
    _comparison(doc, results)
    _codegen(doc, results)
    _reproduce(doc, problem, options)
    return doc


def _summary(doc, problem, results):
    p = results["problem"]
    best = results["best"]
    row = next((r for r in results["comparison"]["rows"] if r["controller"] == best), None)
    doc.add(Paragraph(p["description"] or "(no description)"))
    items = [f"problem file `{portable_path(problem.path)}` (sha256 `{p['sha256'][:16]}...`), "
             f"seed {p['seed']}",
             f"best controller (lowest worst-case RMS error over the "
             f"{p['derived']['n_scenarios']} scenarios): `{best}`"
             + (f", nominal RMS {_nm(row['rms_m'])} nm, worst {_nm(row['worst_rms_m'])} nm"
                if row else ""),
             "numbers: `results.json`; time series at full rate, nominal and in each "
             "controller's worst scenario: `timeseries/<controller>.parquet` and "
             "`timeseries/<controller>_worst.parquet` (zstd Parquet, float64 columns "
             "`t_s,r_m,x_m,y_m,u_V`, the scenario in the file's metadata); provenance and "
             "hashes: `manifest.json`"]
    ilc = results.get("ilc")
    if ilc is not None:
        items.insert(2, f"learned voltage table (`ilc` on `{ilc['base']}`, {ilc['trials']} "
                        f"trials): nominal RMS {_nm(ilc['nominal_rms_m'])} nm, worst "
                        f"{_nm(ilc['worst_rms_m'])} nm (before learning: "
                        f"{_nm(ilc['first_trial']['nominal_rms_m'])} and "
                        f"{_nm(ilc['first_trial']['worst_rms_m'])} nm)")
    opt = results.get("optimal_ff")
    if opt is not None:
        items.insert(2, f"optimal feedforward (the nominal optimum played open loop): nominal "
                        f"RMS {_nm(opt['nominal_rms_m'])} nm, worst {_nm(opt['worst_rms_m'])} nm")
    doc.add(Bullets(tuple(items)))


def _problem(doc, results):
    p = results["problem"]
    spec, der = p["spec"], p["derived"]
    doc.add(Heading(2, "Problem"))
    lin = spec["linear"]
    rows = [(_label(k), fmt(v, 6)) for k, v in lin.items()]
    rows += [(_label(k), fmt(v, 6)) for k, v in spec["hysteresis_params"].items()]
    doc.add(Table(("parameter", "value"), tuple(rows),
                  caption=f"Plant M x'' + D x' + K x = T u - Fh, hysteresis model "
                          f"{spec['hysteresis_model']}", align=("l", "r")))
    a, s = spec["actuator"], spec["sensor"]
    io_rows = [
        ("control period", f"{fmt(spec['Ts_s'], 6)} s ({fmt(1.0 / spec['Ts_s'], 6)} Hz)"),
        ("DAC", "ideal (no quantisation)" if a["ideal"] else
         f"{a['dac_bits']} bit over [{fmt(a['dac_min_V'])}, {fmt(a['dac_max_V'])}] V, LSB "
         f"{fmt(der['dac_lsb_V'], 4)} V ({fmt(der['dac_lsb_actuator_V'], 4)} V at the actuator)"),
        ("amplifier", f"gain {fmt(a['amplifier_gain'])}, output clipped to "
                      f"[{fmt(a['u_min_V'])}, {fmt(a['u_max_V'])}] V"),
        ("sensor", "ideal (no noise, quantisation or delay)" if s["ideal"] else
         f"{s['adc_bits']} bit ADC over [{_um(s['range_min_m'])}, {_um(s['range_max_m'])}] um, "
         f"LSB {fmt(1e9 * der['adc_lsb_m'], 4)} nm, noise {fmt(1e9 * s['noise_rms_m'], 3)} nm RMS"),
        ("computation delay", "0 samples" if s["ideal"] else f"{s['delay_samples']} sample(s)"),
        ("simulation", f"integrator {spec['simulation']['integrator']}, sign "
                       f"{spec['simulation']['sign']}"),
    ]
    doc.add(Table(("I/O chain", "setting"), tuple(io_rows)))
    ref = spec["reference"]
    opts = ", ".join(f"{k} = {fmt(v, 6) if isinstance(v, (int, float)) else v}"
                     for k, v in ref["options"].items())
    var = spec["variation"]
    rel = var["relative"]
    widths = rel if isinstance(rel, (list, tuple)) else [rel] * len(var["parameters"])
    varied = ", ".join(f"{n} +-{fmt(100 * w)} %" for n, w in zip(var["parameters"], widths))
    doc.add(Paragraph(f"Reference: `{ref['signal']}` ({opts}) over {fmt(ref['duration_s'])} s, "
                      f"{der['n_samples']} samples.  Variation of the truth: {varied} "
                      f"({var['design']}), {der['n_scenarios']} scenarios including the nominal "
                      "one."))
    _models(doc, p)
    poles = ", ".join(f"{fmt(re, 5)}" + (f" {'+' if im >= 0 else '-'} {fmt(abs(im), 5)}j" if im else "")
                      for re, im in zip(der["poles_rad_per_s"], der["poles_imag_rad_per_s"]))
    drows = [
        ("natural frequency wn = sqrt(K/M)", f"{fmt(der['wn_rad_per_s'], 5)} rad/s"),
        ("damping ratio D / (2 sqrt(K M))", fmt(der["damping_ratio"], 4)),
        ("poles of M s^2 + D s + K", f"{poles} rad/s"),
        ("static gain T/K", f"{fmt(der['static_gain_m_per_V'], 4)} m/V"),
        ("static voltage for the reference peak", f"{fmt(der['voltage_for_amplitude_V'], 4)} V"),
        ("DAC LSB", f"{fmt(der['dac_lsb_V'], 4)} V ({fmt(der['dac_lsb_actuator_V'], 4)} V at the "
                    "actuator)"),
        ("ADC LSB", f"{fmt(der['adc_lsb_m'], 4)} m"),
    ]
    if "dahl_gdc_N" in der:
        drows.append(("Dahl force after long travel Gdc = b1/a2", f"{fmt(der['dahl_gdc_N'], 4)} N"))
        if der.get("dahl_spatial_period_m"):
            drows.append(("Dahl spatial period", f"{fmt(der['dahl_spatial_period_m'], 4)} m"))
    doc.add(Table(("derived quantity", "value"), tuple(drows), align=("l", "r")))


def _models(doc, p):
    """Which model the controllers were designed on, and which stage the loop ran on."""
    models = p.get("models")
    if not models:
        return
    d, t = models["design"], models["truth"]
    kind = ("identified by least squares on the record of the truth" if d["kind"] == "identified"
            else "the problem's [plant], [hysteresis] and [creep]")
    run_on = ("the problem's [truth]" if t["given"] else "the design model itself (no [truth])")
    unc = p.get("design_uncertainty")
    seen = ""
    if unc:
        u = unc["uncertainty"]
        rel = u["relative"]
        widths = rel if isinstance(rel, (list, tuple)) else [rel] * len(u["parameters"])
        varied = ", ".join(f"{n} +-{fmt(100 * w)} %" for n, w in zip(u["parameters"], widths))
        seen = (f"  Every design step (the tuner's objective and margins, rc's ranking, the "
                f"learning law and its certificate, the optimal feedforward, IMC's internal "
                f"model) saw the design model under its uncertainty only: "
                f"{varied or 'none'} ({u['design']}, {unc['n_scenarios']} design scenarios).  "
                "The truth produced the records, the learning trials and the reported metrics.")
    doc.add(Paragraph(f"Designed on: {kind} ({d['description']}).  Run on: {run_on} "
                      f"({t['description']}); every metric below is the truth's.{seen}"))
    names = list(dict.fromkeys(list(d["params"]) + list(t["params"])))
    rows = tuple((_label(k), fmt(d["params"].get(k), 6), fmt(t["params"].get(k), 6))
                 for k in names)
    doc.add(Table(("parameter", "design model", "truth"), rows, align=("l", "r", "r")))


def _identification(doc, results, series):
    ident = results["identification"]
    rec, lsq, pso = ident["record"], ident["lsq"], ident["pso"]
    doc.add(Heading(2, "Identification"))
    src = rec["source"]
    if src["kind"] == "synthetic":
        exc = src["excitation"] or {}
        text = (f"Synthetic records of the truth (the stage the loop runs on), driven open "
                f"loop through its I/O chain by a `{exc.get('signal')}` voltage around {fmt(exc.get('u_offset_V'), 4)} V "
                f"(seeds {rec['seeds'].get('train')} for fitting, {rec['seeds'].get('validation')} "
                "for validation): the reference parameters below are the truth.")
    else:
        text = (f"Measured record `{src['file']}`: the first "
                f"{fmt(100 * (1 - src['validation_fraction']))} % fits, the rest validates; the "
                "reference parameters are the problem's values.")
    doc.add(Paragraph(text + f"  Fit record: {rec['train']['n']} samples at "
                             f"{fmt(rec['train']['Ts_s'], 4)} s; validation: "
                             f"{rec['validation']['n']} samples."))
    ref = ident["reference_params"]
    rows = []
    # the reference's parameters, then those of an identification model the truth does not
    # have (a design model of another family: its fitted values have no reference)
    for k in list(ref) + [k for k in lsq["params"] if k not in ref]:
        fitted = k in lsq["fitted"]
        est = "(held)" if k in lsq["params"] else "- (not in the model)"
        rows.append((_label(k), fmt(ref[k], 6) if k in ref else "-",
                     fmt(lsq["params"].get(k), 6) if fitted else est,
                     fmt(pso["params"].get(k), 6) if fitted else est,
                     (f"[{fmt(pso['box'][k][0], 3)}, {fmt(pso['box'][k][1], 3)}]"
                      if k in pso.get("box", {}) else "-")))
    doc.add(Table(("parameter", f"reference: {ident['reference_kind']}", "LSQ", "PSO",
                   "search box"), tuple(rows), align=("l", "r", "r", "r", "l")))
    mrows = []
    for label, r in (("least squares", lsq), ("particle swarm", pso)):
        mrows.append((label, _nm(r["fit_rms_m"]), _nm(r["validation_rms_m"]),
                      str(r["evaluations"]), fmt(r["wall_s"], 3), fmt(r["converged"]),
                      r["message"][:160]))
    doc.add(Table(("method", "fit RMS (nm)", "validation RMS (nm)", "evaluations", "wall (s)",
                   "converged", "message"), tuple(mrows),
                  align=("l", "r", "r", "r", "r", "l", "l")))
    if lsq.get("not_identifiable"):
        doc.add(Paragraph("Not identifiable from this record (least-squares covariance): "
                          + ", ".join(f"`{n}`" for n in lsq["not_identifiable"])
                          + ".  The output is unchanged when M, D, K and T are scaled together, "
                            "so fitting all four leaves one direction free; the fit RMS, not the "
                            "parameter values, is what both methods are judged on."))
    doc.add(Figure("identification_convergence", F.convergence(
        {"least squares": lsq.get("history", []), "particle swarm": pso.get("history", [])}),
        "Best fit RMS against model evaluations (a least-squares evaluation also computes the "
        "sensitivities)."))
    frf = lsq.get("frf") or {}
    if frf.get("available") and frf.get("model_G_re"):
        import numpy as np

        data = np.asarray(frf["G_re"]) + 1j * np.asarray(frf["G_im"])
        model = np.asarray(frf["model_G_re"]) + 1j * np.asarray(frf["model_G_im"])
        located = frf.get("mode_start")
        doc.add(Figure("identification_frf", F.frf(
            frf["f_Hz"], data, model, "Fit record's FRF and the identified model's"),
            f"The fit record's frequency response at its {len(frf['f_Hz'])} excitation lines "
            f"({frf['n_periods']} periods; `identification.lsq.frf`) and the least-squares "
            "model's linear part (hysteresis left out)"
            + (f"; the structural mode the FRF shows, where the fit started: "
               f"{fmt(located['mode_frequency_Hz'], 5)} Hz, damping ratio "
               f"{fmt(located['mode_damping_ratio'], 3)}" if located else "") + "."))
    fit = series.get("identification/validation_fit.parquet")
    if fit is not None:
        doc.add(Figure("identification_validation", F.identification_fit(
            fit["t_s"], fit["x_m"], {"LSQ": fit["x_lsq_m"], "PSO": fit["x_pso_m"]},
            "Validation record: measured and simulated displacement"),
            "Validation record and the two estimated models simulated on its input "
            "(`identification/validation_fit.parquet`)."))


def _controllers(doc, results, series):
    doc.add(Heading(2, "Controllers"))
    doc.add(Paragraph(f"Each controller tuned over the variation scenarios, then simulated "
                      f"over the full horizon with exact quantisers, nominally (the thesis' "
                      f"{THESIS_FIGURES}: u-x loop, tracking, tracking error) and in its worst "
                      "scenario (the largest RMS error), and its loop linearised at rest for the "
                      "sensitivity S and complementary sensitivity T."))
    for name, c in results["controllers"].items():
        tune, m, la = c["tune"], c["metrics"], c["analysis"]
        opts = ", ".join(f"{k} = {v}" for k, v in tune["options"].items())
        doc.add(Heading(3, f"{name}" + (f" ({opts})" if opts else "")))
        prow = tuple((k, fmt(v, 6), "tuned" if k in tune["tuned"] else "fixed")
                     for k, v in tune["params"].items())
        doc.add(Table(("parameter", "value", ""), prow, align=("l", "r", "l")))
        rows = [
            ("RMS error, nominal", f"{_nm(m['rms_m'])} nm ({fmt(m['rms_pct'], 4)} %)"),
            ("peak-to-peak error, nominal", f"{_nm(m['pp_m'])} nm ({fmt(m['pp_pct'], 4)} %)"),
            ("RMS error, worst / mean over scenarios",
             f"{_nm(tune['worst_rms_m'])} / {_nm(tune['mean_rms_m'])} nm"),
            ("worst scenario", _worst_text(c)),
            *((("RMS error on the design model, nominal",
                 f"{_nm(c['design_model_metrics'].get('rms_m'))} nm (the truth: "
                 f"{_nm(m['rms_m'])} nm)"),) if c.get("design_model_metrics") else ()),
            ("simulation accuracy", _accuracy_text(c)),
            ("u-x loop area (last period)", f"{fmt(m['loop_area_Vm'], 4)} V m"),
            ("voltage range", f"[{fmt(tune['u_min_V'], 4)}, {fmt(tune['u_max_V'], 4)}] V, "
                              f"{fmt(100 * tune['saturation_fraction'], 3)} % of samples at a limit"),
            ("tuning", f"{tune['optimizer']}, {tune['objective']} case, {tune['evaluations']} "
                       f"evaluations, {fmt(tune['wall_s'], 3)} s: {tune['message'][:120]}"),
            *((("designed on", _design_text(tune["design"])),) if tune.get("design") else ()),
        ]
        rows += _last_period_rows(results, c, series)
        if la.get("available"):
            rows.append(("loop (linearised)",
                         f"{'stable' if la['stable'] else 'not strictly stable'} (largest "
                         f"closed-loop pole magnitude {fmt(la.get('spectral_radius'), 6)}), gain margin "
                         f"{fmt(la['gain_margin_dB'], 4)} dB, phase margin "
                         f"{fmt(la['phase_margin_deg'], 4)} deg, peak |S| {fmt(la['peak_S'], 4)}, "
                         f"peak |T| {fmt(la['peak_T'], 4)}"))
        else:
            rows.append(("loop (linearised)", f"not available: {la.get('reason', '')}"))
        doc.add(Table(("metric", "value"), tuple(rows)))
        ts = series[c["timeseries"]["nominal"]]
        doc.add(Figure(f"{name}_loop", F.hysteresis_loop(ts["u_V"], ts["x_m"],
                                                         f"{name}: u-x loop"),
                       f"{name}: position against the voltage at the actuator."))
        doc.add(Figure(f"{name}_tracking", F.tracking(ts["t_s"], ts["r_m"], ts["x_m"],
                                                      f"{name}: set-point tracking"),
                       f"{name}: reference and position."))
        doc.add(Figure(f"{name}_error", F.tracking_error(ts["t_s"], ts["r_m"] - ts["x_m"],
                                                         f"{name}: tracking error"),
                       f"{name}: tracking error r - x (true position)."))
        if la.get("available"):
            doc.add(Figure(f"{name}_sensitivity", F.sensitivity(
                la["f_Hz"], la["S_mag"], la["T_mag"], f"{name}: |S| and |T|"),
                f"{name}: sensitivity and complementary sensitivity of the linearised loop."))


def _design_text(design: dict) -> str:
    """What a tuning saw: the design model, its scenarios and the design objective there."""
    text = f"the design model ({design['model']}) over {design['n_scenarios']} design scenarios"
    if design.get("worst_rms_m") is not None:
        text += (f"; its RMS error there: nominal {_nm(design.get('rms_m'))} nm, worst "
                 f"{_nm(design['worst_rms_m'])} nm")
    return text


def _not_designed(doc, results):
    """The controllers the flow could not design, and why (the rest is published)."""
    refused = results.get("not_designed") or {}
    if not refused:
        return
    doc.add(Heading(2, "Not designed"))
    doc.add(Table(("controller", "stage", "reason"),
                  tuple((n, f"`{r['stage']}`", r["reason"][:300]) for n, r in refused.items()),
                  align=("l", "l", "l")))


def _period_samples(results) -> int | None:
    """Samples in one reference period (None: aperiodic, or a period not a whole number of
    samples, or a horizon shorter than two periods)."""
    from studio.signals import period_s

    spec = results["problem"]["spec"]
    ref = spec["reference"]
    period = period_s(ref["signal"], **ref["options"])
    if period is None:
        return None
    n = round(period / spec["Ts_s"])
    if n < 1 or abs(n * spec["Ts_s"] - period) > 1e-9 * period:
        return None
    return n if 2 * n <= results["problem"]["derived"]["n_samples"] else None


def _last_period_rows(results, c, series) -> list:
    """For a periodic reference: the RMS error over the horizon's last period, from the
    nominal and worst-scenario series (a learning loop's figure once it has learned), and for
    ``rc`` the tuner's steady state on the extended reference."""
    import numpy as np

    n = _period_samples(results)
    if n is None:
        return []
    last = []
    for key in ("nominal", "worst"):
        ts = series[c["timeseries"][key]]
        e = (np.asarray(ts["r_m"]) - np.asarray(ts["x_m"]))[-n:]
        last.append(float(np.sqrt(np.mean(e ** 2))))
    rows = [("RMS error over the last period, nominal / worst scenario",
             f"{_nm(last[0])} / {_nm(last[1])} nm (the last {n} samples of the two series)")]
    rc = (c["tune"].get("extra") or {}).get("rc") or {}
    if rc.get("steady_periods"):
        on = (", on the design model" if results["problem"].get("models", {}).get(
            "truth", {}).get("given") else "")
        rows.append((f"steady state (tuning{on})",
                     f"worst / nominal over the scenarios {_nm(rc['worst_last_period_rms_m'])} / "
                     f"{_nm(rc['nominal_last_period_rms_m'])} nm in the last of "
                     f"{rc['steady_periods']} periods of the reference extended until "
                     f"{'settled' if rc.get('steady_settled') else 'the cap (not settled)'}"))
    return rows


def _accuracy_text(c):
    """The runs' own accuracy check (:func:`studio.simulate.accuracy_check`)."""
    parts = []
    for label, a in (c.get("accuracy") or {}).items():
        if not a:
            continue
        parts.append(f"{label}: x deviates {fmt(1e9 * a['rms_dx_m'], 3)} nm RMS "
                     f"({fmt(1e9 * a['max_abs_dx_m'], 3)} nm max) from {a['reference']} "
                     f"at {a['reference_substeps']} sub-steps "
                     f"({a['substeps']} sub-step(s) per period"
                     f"{'' if a.get('converged', True) else ', NOT within the tolerance'})")
    return "; ".join(parts) if parts else "not checked"


def _worst_text(c):
    w = c["worst_scenario"]
    over = ", ".join(f"{_label(k)} = {fmt(v, 6)}" for k, v in w["overrides"].items())
    m = w.get("metrics", {})
    nums = (f"RMS {_nm(m['rms_m'])} nm, p-p {_nm(m['pp_m'])} nm" if "rms_m" in m else
            f"metrics not available: {m.get('reason', '')}")
    return (f"scenario {w['index']} ({over or 'nominal'}): {nums}; "
            f"series `{c['timeseries']['worst']}`")


def _comparison(doc, results):
    rows = results["comparison"]["rows"]
    doc.add(Heading(2, "Comparison with the thesis"))
    t2 = tuple((r["label"], _nm(r["pp_m"]), fmt(r["pp_pct"], 4), _nm(r["rms_m"]),
                fmt(r["rms_pct"], 4), _nm(r["thesis_pp_m"]), _nm(r["thesis_rms_m"]),
                fmt(r["better_nominal"])) for r in rows)
    doc.add(Table(("controller", "p-p (nm)", "p-p (%)", "RMS (nm)", "RMS (%)", "thesis p-p (nm)",
                   "thesis RMS (nm)", "below thesis"), t2,
                  caption="Table 2: tracking error, nominal plant (studio beside the thesis)",
                  align=("l",) + ("r",) * 6 + ("l",)))
    t3 = tuple((r["label"], _nm(r["worst_rms_m"]), _nm(r["mean_rms_m"]),
                _nm(r["thesis_var_rms_m"]), fmt(r["better_variation"])) for r in rows)
    doc.add(Table(("controller", "worst RMS (nm)", "mean RMS (nm)", "thesis RMS under +-2 % (nm)",
                   "below thesis"), t3,
                  caption="Table 3: RMS error under parameter variation (studio beside the thesis)",
                  align=("l", "r", "r", "r", "l")))
    doc.add(Paragraph("The thesis simulated an ideal loop at 100 Hz over 10 s; a problem with a "
                      "realistic I/O chain (quantisers, noise, delay) or another horizon is not "
                      "the same experiment, so the thesis' numbers are an anchor, not a target "
                      "reproduced digit for digit."))
    truth = results["problem"].get("models", {}).get("truth", {})
    if truth.get("given"):
        t4 = []
        for r in rows:
            c = results["controllers"][r["controller"]]
            dm = c.get("design_model_metrics") or {}
            t4.append((r["label"], _nm(dm.get("rms_m")), _nm(r["rms_m"]),
                       _nm(r["worst_rms_m"])))
        doc.add(Table(("controller", "design model RMS (nm)", "truth RMS, nominal (nm)",
                       "truth RMS, worst (nm)"), tuple(t4),
                      caption="Designed on one model, run on another: RMS tracking error on "
                              "the design model and on the truth", align=("l", "r", "r", "r")))
    doc.add(Figure("comparison", F.comparison(rows), "RMS tracking error per controller, "
                   "nominal and worst case, beside the thesis' Table 2 and Table 3."))


def _memory_text(c: dict) -> str:
    """The memory row of a module with a long state (``codegen.json`` ``memory``)."""
    m = c["memory"]
    return (f"{m['period_samples']} samples per period; {m['c_state_bytes']} bytes of state, "
            f"{m['c_initial_state_bytes']} of const initial state, {m['c_step_stack_bytes']} of "
            f"stack per step: {fmt(100 * m['c_c6713_l2_fraction'], 3)} % of the C6713's 256 KB "
            f"L2, {fmt(100 * m['c_stm32f407_sram_fraction'], 3)} % of an STM32F407's 192 KB SRAM")


def _codegen(doc, results):
    doc.add(Heading(2, "C code for the DSP"))
    doc.add(Paragraph("Each module is the controller's own CasADi step function exported as C "
                      "(`studio.codegen`), built strictly, compared with the model step by step "
                      "open loop and in the closed loop (software in the loop: the simulated "
                      "stage with the compiled controller), run under sanitizers, cross-built for "
                      "a single-precision FPU and its instructions per step counted."))
    for purpose, c in results["codegen"].items():
        title = ("best controller" if purpose == "best" else
                 "feedforward as the thesis ran it on its DSP")
        doc.add(Heading(3, f"{c['controller']}: {title}"))
        ver = c.get("verify") or {}
        cmp_ = ver.get("comparison") or {}
        sil = c.get("sil") or {}
        compiles = ver.get("compiles", [])
        ref = c.get("reference", {})
        ref_text = (f"`{ref.get('signal')}` ("
                    + ", ".join(f"{k} = {fmt(v, 6)}" for k, v in ref.get("options", {}).items())
                    + ")")

        def flag(v):
            return "skipped (tool not found)" if v is None else ("passed" if v else "FAILED")

        rows = [
            ("verdict", "all checks passed" if c.get("ok") else
             "FAILED: " + "; ".join(c.get("problems", []))[:400]),
            ("precision", c["precision"]),
            ("strict compiles (C89, -Werror)",
             f"{sum(1 for r in compiles if r.get('ok'))} of {len(compiles)} clean "
             f"({', '.join(c.get('compilers', []))})"),
            ("C against model, open loop",
             f"{cmp_.get('n_steps', '-')} steps: max |du| {fmt(cmp_.get('max_abs_du_V'), 3)} V"
             + (f", {fmt(cmp_.get('max_ulp'), 3)} ulp" if c["precision"] == "float" else "")),
            ("software in the loop",
             f"{sil.get('n_samples', '-')} samples of {ref_text}: max |du| "
             f"{fmt(sil.get('max_abs_du_V'), 3)} V; tracking RMS {_nm(sil.get('sil_rms_m'))} nm "
             f"with the C, {_nm(sil.get('python_rms_m'))} nm with the model"),
            ("sanitizers (ASan + UBSan)", flag(c.get("sanitizer_ok"))),
            ("Cortex-M4 single-precision build", flag(c.get("cross_ok"))),
            ("instructions per step (callgrind, host -O2)",
             "skipped (valgrind not found)" if c.get("instructions_per_step") is None else
             f"{c['instructions_per_step']} (budget of a 25 kHz loop on the 225 MHz C6713: "
             f"{c.get('budget_cycles')} cycles)"),
            ("files", f"`{c['dir']}/`: {c['prefix']}.h, {c['prefix']}.c, main.c (host harness), "
                      "dsk6713_main.c (CCS skeleton), codegen.json"),
        ]
        if c.get("memory"):
            rows.append(("memory (a period of the reference in the state)", _memory_text(c)))
        if c.get("warnings"):
            rows.append(("export warnings", "; ".join(c["warnings"])[:300]))
        if c.get("skipped"):
            rows.append(("skipped checks", "; ".join(c["skipped"])[:300]))
        doc.add(Table(("check", "result"), tuple(rows)))
        p = c["prefix"]
        preview = c.get("preview_samples", 0)
        doc.add(Paragraph("To run it on the TMS320C6713 DSK:"))
        doc.add(Bullets((
            f"add `{p}.c`, `{p}.h` and `dsk6713_main.c` from `{c['dir']}/` to a Code Composer "
            "Studio project; link `dsk6713bsl.lib`, `csl6713.lib` and `rts6700.lib`",
            "complete the TODOs of `dsk6713_main.c` (converter scaling from the ADC/DAC and the "
            "amplifier gain, the interrupt vector)",
            f"declare a `{p}_state s`, call `{p}_init(&s)` once; in the timer ISR, every control "
            f"period, read the position y (m) and write `u = {p}_step(&s, r, y)` (V), with r the "
            f"reference {preview} sample(s) ahead (the controller's preview)",
            f"on a host: `gcc -O2 {p}.c main.c -o harness` and feed it lines `r y` (m) on stdin "
            "to see the voltages it computes",
        )))


def _reproduce(doc, problem, options):
    doc.add(Heading(2, "Reproduce"))
    doc.add(Code(f"studio run {portable_path(problem.path)} --force", "sh"))
    doc.add(Paragraph("Flow settings of this run (`manifest.json` has them too):"))
    doc.add(Code("\n".join(f"{k} = {v}" for k, v in options.to_dict().items())))
    doc.add(Paragraph("Every figure is drawn from `results.json` and the Parquet files of this "
                      "directory by `studio.report.figures`; `manifest.json` lists the package "
                      "versions, the platform, the commit, the seeds, each stage's wall time and "
                      "the hash of every numeric result and series.  `studio run --check DIR` "
                      "(DIR: this directory) runs the flow again into a temporary directory and "
                      "names every result whose hash differs from this manifest's."))
