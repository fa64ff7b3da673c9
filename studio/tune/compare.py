"""Side-by-side comparison of the studio's tuned controllers with the thesis' Table 2 and Table 3."""

from __future__ import annotations

from dataclasses import dataclass, field

from studio.controllers.registry import THESIS_CONTROLLERS

#: the thesis' numbers (SPEC section 6): p-p error, RMS error, RMS under +-2 % (m)
THESIS_TABLE = {
    "ff": ("feedforward", 2.0e-6, 6.0e-7, 1.821e-6),
    "ff-pid": ("feedforward + feedback", 1.5e-6, 5.85e-7, 1.79e-6),
    "imc": ("IMC", 1.2e-6, 5.8e-7, 4.056e-7),
    "mimc": ("modified IMC", 7.0e-8, 1.36e-8, 7.17e-7),
    "imc2dof": ("two-DOF IMC (ff set-point)", 1.5e-7, 5.82e-8, None),
    "fuzzy": ("fuzzy (+ feedforward)", 1.3e-6, 5.82e-7, 4.67e-7),
}
#: labels of the controllers beyond the thesis' (which has no numbers for them)
LABELS = {"pid": "PID", "damped-pi": "damped tracking (PI + damping filter)",
          "rc": "repetitive control (on its base)", "ilc": "ILC table (last trial)",
          "optimal-ff": "optimal ff (nominal)"}
DEFAULT_FILTER_ORDER = 2
#: structural choices the comparison uses per controller (filter order and shape of the IMC
#: family): the slow-pole filter removes the stage's 0.1 s pole from the disturbance response,
#: which a pure low-pass IMC leaves as a tail (measured: 55 nm against ~7 nm RMS on thesis.toml)
DESIGNS = {
    "imc": {"filter_order": 3, "filter_type": "slow-pole"},
    "imc2dof": {"filter_order": 3, "filter_type": "slow-pole"},
    "mimc": {"filter_order": 2},
}


def design_for(problem, name: str) -> dict:
    """The structural choice for ``name`` on ``problem``: :data:`DESIGNS`, except that the
    slow-pole filter (which cancels a real slow pole) falls back to the low-pass filter of order
    2 for a stage with complex (lightly damped) poles."""
    design = dict(DESIGNS.get(name, {}))
    if design.get("filter_type") == "slow-pole" and problem.linear.damping_ratio < 1.0:
        design = {"filter_order": 2}
    return design


@dataclass
class Comparison:
    """Tuned results per controller and the amplitude used for percentages."""

    amplitude_m: float
    results: dict = field(default_factory=dict)

    def rows(self) -> list[dict]:
        out = []
        for name, r in self.results.items():
            label, t_pp, t_rms, t_var = THESIS_TABLE.get(
                name, (LABELS.get(name, name), None, None, None))
            out.append({
                "controller": name, "label": label, "options": r.options,
                "pp_m": r.pp_m, "rms_m": r.rms_m,
                "pp_pct": 100 * r.pp_m / self.amplitude_m, "rms_pct": 100 * r.rms_m / self.amplitude_m,
                "worst_rms_m": r.worst_rms_m, "mean_rms_m": r.mean_rms_m,
                "thesis_pp_m": t_pp, "thesis_rms_m": t_rms, "thesis_var_rms_m": t_var,
                "better_nominal": t_rms is None or r.rms_m < t_rms,
                "better_variation": t_var is None or r.worst_rms_m < t_var,
                "ten_x_where_above_100nm": all(
                    ours < ref / 10 for ours, ref in ((r.rms_m, t_rms), (r.worst_rms_m, t_var))
                    if ref is not None and ref > 100e-9),
            })
        return out

    def to_dict(self) -> dict:
        return {"amplitude_m": self.amplitude_m, "rows": self.rows(),
                "results": {k: v.to_dict() for k, v in self.results.items()}}


def compare(problem, controllers=None, params_dir=None, optimizer="gradient", objective="worst",
            executor=None, progress=None, filter_order=None, any_problem=False) -> Comparison:
    """Tune (or load from ``params_dir/<name>.json`` and re-evaluate) every controller.

    A loaded file is validated by :func:`studio.tune.params_file.load_params` (for another
    problem only with ``any_problem``).

    ``progress(name, i, n)`` is called before each controller.  The IMC family uses the
    structural choices of :data:`DESIGNS` unless ``filter_order`` is given.  ``"ilc"`` and
    ``"optimal-ff"`` (:data:`studio.tune.compare_tables.TABLE_ROWS`) are voltage tables,
    learned or optimised every time (:mod:`studio.tune.compare_tables`); ``ilc`` on a feedback
    base ([flow] ilc_base) needs that controller compared before it.
    """
    from pathlib import Path

    from studio.tune.params_file import load_params
    from studio.controllers.registry import build_controller
    from studio.tune.compare_tables import TABLE_ROWS, learned_result, optimal_ff_result
    from studio.tune.tuner import evaluate, tune, TuneResult, _margins
    import numpy as np

    names = controllers or THESIS_CONTROLLERS
    r = problem.reference_m()
    comp = Comparison(amplitude_m=float(np.max(r) - np.min(r)))
    for i, name in enumerate(names):
        if progress:
            progress(name, i, len(names))
        design = design_for(problem, name)
        if filter_order is not None and name in DESIGNS:
            design = {"filter_order": filter_order}
        path = Path(params_dir) / f"{name}.json" if params_dir else None
        if name in TABLE_ROWS:
            comp.results[name] = (learned_result(problem, comp.results) if name == "ilc"
                                  else optimal_ff_result(problem))
        elif path is not None and path.is_file():
            doc = load_params(path, name, problem, any_problem)
            ctrl = build_controller(problem, name, doc["params"], **doc["options"])
            ev = evaluate(problem, ctrl, problem.scenarios(), executor)
            rms = ev["rms_m"]
            comp.results[name] = TuneResult(
                controller=name, options=doc["options"], params=dict(ctrl.params), tuned=[],
                objective=objective, optimizer="loaded", rms_m=rms[0], pp_m=ev["pp_m"][0],
                worst_rms_m=float(max(rms)), mean_rms_m=float(np.mean(rms)), scenario_rms_m=rms,
                scenario_pp_m=ev["pp_m"], u_min_V=ev["u_min_V"], u_max_V=ev["u_max_V"],
                saturation_fraction=ev["saturation_fraction"], margins=_margins(problem, ctrl),
                constraints={}, evaluations=0, wall_s=0.0, converged=True,
                message=f"loaded from {path}")
        else:
            comp.results[name] = tune(problem, name, optimizer=optimizer, objective=objective,
                                      executor=executor, **design)
    return comp


def format_tables(comp: Comparison) -> str:
    """Table 2 (nominal) and Table 3 (under variation) as plain text, beside the thesis."""
    def nm(v):
        return "-" if v is None else f"{v:.3g}"

    lines = ["Table 2: tracking error, nominal plant (studio | thesis)",
             f"{'controller':26s} {'p-p m':>10s} {'p-p %':>8s} {'RMS m':>10s} {'RMS %':>8s}"
             f" | {'p-p m':>9s} {'RMS m':>9s}"]
    for row in comp.rows():
        lines.append(f"{row['label']:26s} {row['pp_m']:10.3g} {row['pp_pct']:8.4f} "
                     f"{row['rms_m']:10.3g} {row['rms_pct']:8.4f} | {nm(row['thesis_pp_m']):>9s} "
                     f"{nm(row['thesis_rms_m']):>9s}")
    lines += ["", "Table 3: RMS error under parameter variation (worst and mean over scenarios)",
              f"{'controller':26s} {'worst m':>10s} {'mean m':>10s} | {'thesis m':>9s}"]
    for row in comp.rows():
        lines.append(f"{row['label']:26s} {row['worst_rms_m']:10.3g} {row['mean_rms_m']:10.3g} | "
                     f"{nm(row['thesis_var_rms_m']):>9s}")
    return "\n".join(lines)
