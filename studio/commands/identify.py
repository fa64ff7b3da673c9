"""``studio identify``: fit the problem's model to a measured record (least squares and/or PSO).

Reads a record (``t_s,u_V,x_m``), fits the named parameters (the others keep the problem's
values), prints the estimates with standard errors, and with ``--out DIR`` writes

- ``identified_<method>.toml``: a problem-file fragment (``[plant]`` and ``[hysteresis]`` with
  the problem file's key names) to merge into a problem;
- ``fit.png``: measured and model displacement, and the residual, on the training (and
  validation) record;
- ``convergence.png``: best RMS against model evaluations for each method;
- ``result.json``: everything, including the histories.

Nothing is overwritten without ``--force`` (nor a file a concurrent run wrote meanwhile); every
file is written atomically (:mod:`studio.outputs`).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from studio.commands._common import (
    add_force, add_json, add_problem, iterations_type, load, number_type, seed_type)
from studio.outputs import check_out_dir, write_text
from studio.errors import DataError, StudioError

__all__ = ["add_parser", "run", "identify", "fragment_toml"]

_JSON_KEYS = ("method", "model", "params", "stderr", "fit_rms_m", "validation_rms_m",
              "evaluations", "wall_s", "converged", "message", "fitted", "not_identifiable",
              "initial_state", "correlation")


def add_parser(sub):
    p = sub.add_parser(
        "identify", help="identify the stage model from a measured record",
        description="Fit parameters of the problem's plant model to a measured record "
                    "(t_s,u_V,x_m) by output-error least squares with exact CasADi derivatives "
                    "and/or by the thesis' particle swarm; report estimates, standard errors and "
                    "what the record cannot identify.")
    add_problem(p)
    p.add_argument("--data", required=True, metavar="TRAIN.csv", help="training record")
    p.add_argument("--validate", default=None, metavar="VALID.csv",
                   help="validation record, scored with the parameters frozen")
    p.add_argument("--method", choices=["lsq", "pso", "both"], default="lsq",
                   help="least squares (default), the thesis' PSO, or both")
    p.add_argument("--fit", default=None, metavar="NAMES",
                   help="comma-separated parameters to fit: M,D,K,T or full names "
                        "(a1_per_m, mass_kg ...); default: the problem's [identification] fit")
    p.add_argument("--model", choices=["dahl2", "bouc-wen"], default=None,
                   help="hysteresis model (default: the problem's)")
    p.add_argument("--seed", type=seed_type(), default=None,
                   help="PSO seed (default: the problem's seed)")
    p.add_argument("--max-iter", type=iterations_type(), default=None, metavar="N",
                   help="iterations: least-squares evaluations (default 200) and PSO iterations "
                        "(default 2000)")
    p.add_argument("--hold", choices=["foh", "zoh"], default="foh",
                   help="how the record's voltage behaves between samples: linear (foh, a "
                        "smoothly sampled measured voltage; default) or held over each period "
                        "(zoh: a DAC's or wave generator's output, as 'studio device identify' "
                        "records it)")
    p.add_argument("--skip", type=number_type(at_least=0.0, unit="s"), default=0.0, metavar="S",
                   help="ignore the first S seconds of each record in the cost")
    p.add_argument("--estimate-initial-state", action="store_true",
                   help="fit the sensor offset and initial hysteresis state (default: the "
                        "record starts at rest)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="write the problem fragment, figures and result.json to DIR")
    add_force(p)
    add_json(p)
    p.set_defaults(func=run)


# -- the flow ----------------------------------------------------------------------------------

def _check_input(record, other=None):
    where = str(record.path) if record.path else "record"
    if record.input_unit != "V":
        raise DataError(f"input column {record.input_name} is in {record.input_unit}; the "
                        "stage model is driven by the voltage (T in N/V), name it u_V",
                        where=where)
    if other is not None and other.input_unit != record.input_unit:
        raise DataError("training and validation inputs differ in unit", where=where)


def identify(problem, train, validation=None, *, method: str = "lsq", fit=None, model=None,
             seed=None, max_iter=None, skip_s: float = 0.0,
             estimate_initial_state: bool = False, progress: bool = True) -> list:
    """Run the chosen method(s) and return their :class:`~studio.identify.result.IdentResult`.

    Parameters are those of the command line (``max_iter`` None: each method's default).
    """
    from studio.identify.lsq import LeastSquares
    from studio.identify.parameters import make_plant, resolve_fit
    from studio.identify.swarm import SwarmFit

    if max_iter is not None and (isinstance(max_iter, bool) or int(max_iter) < 1):
        raise StudioError(f"--max-iter must be >= 1, got {max_iter}", "--max-iter")
    _check_input(train, validation)
    if validation is not None:
        _check_input(validation)
    plant = make_plant(problem, model, train)
    fit_names = resolve_fit(fit, plant.param_names) if fit is not None else None
    out = []
    if method in ("lsq", "both"):
        out.append(LeastSquares(model=model, skip_s=skip_s,
                                estimate_initial_state=estimate_initial_state,
                                max_iter=200 if max_iter is None else max_iter)
                   .fit(problem, train, fit=fit_names, validation=validation))
    if method in ("pso", "both"):
        out.append(SwarmFit(model=model, seed=problem.seed if seed is None else seed,
                            max_iter=2000 if max_iter is None else max_iter, skip_s=skip_s,
                            estimate_initial_state=estimate_initial_state, progress=progress)
                   .fit(problem, train, fit=fit_names, validation=validation))
    return out


# -- outputs -----------------------------------------------------------------------------------

def fragment_toml(result, problem, source: str = "") -> str:
    """The identified parameters as a problem-file fragment (``[plant]``, ``[hysteresis]``)."""
    from studio.models.plant import PLANT_KEYS

    inv = {v: k for k, v in PLANT_KEYS.items()}
    p = result.params
    lines = [f"# Identified by `studio identify --method {result.method}`"
             + (f" from {source}" if source else ""),
             f"# fit RMS {result.fit_rms_m:.6g} m"
             + (f", validation RMS {result.validation_rms_m:.6g} m"
                if result.validation_rms_m is not None else "")
             + f"; fitted: {', '.join(result.fitted)}",
             f"# problem: {problem.name} (sha256 {problem.sha256[:12]})"]
    if result.not_identifiable:
        lines.append(f"# not identifiable from the record: {', '.join(result.not_identifiable)}")
    lines.append("")

    def entry(key, name):
        val = float(p[name])
        note = ""
        if name in result.stderr and result.stderr[name] is not None:
            note = f"  # +- {float(result.stderr[name]):.3g} (1 sigma)"
        elif name not in result.fitted:
            note = "  # held"
        return f"{key} = {val!r}{note}"

    lines.append("[plant]")
    for name in ("M_kg", "D_Ns_per_m", "K_N_per_m", "T_N_per_V"):
        lines.append(entry(inv[name], name))
    lines.append("")
    lines.append("[hysteresis]")
    lines.append(f'model = "{result.model}"')
    for name in p:
        if name not in inv:
            lines.append(entry(name, name))
    return "\n".join(lines) + "\n"


def _atomic_savefig(fig, path: Path, force: bool):
    from studio.outputs import atomic_file

    with atomic_file(path, force, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110)


def _figures(results, problem, train, validation, skip_s, out: Path, force: bool):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from studio.identify.output_error import predict

    records = [("training", train)] + ([("validation", validation)] if validation else [])
    fig, axes = plt.subplots(2, len(records), figsize=(6.5 * len(records), 6), squeeze=False,
                             sharex="col")
    for j, (label, rec) in enumerate(records):
        t = rec.t_s
        axes[0, j].plot(t, rec.x_m * 1e6, "k", lw=1.0, label="measured")
        for r in results:
            ic = r.initial_state if label == "training" else r.extra.get(
                "validation_initial_state", {})
            y = predict(problem, rec, r, initial_state=ic or None)
            axes[0, j].plot(t, y * 1e6, lw=0.8, label=f"{r.method} ({r.model})")
            axes[1, j].plot(t, (y - rec.x_m) * 1e6, lw=0.6, label=r.method)
        for ax in axes[:, j]:
            if skip_s > 0:
                ax.axvspan(t[0], t[0] + skip_s, color="0.9", zorder=0)
            ax.grid(alpha=0.3)
        axes[0, j].set_title(f"{label}: {rec.path.name if rec.path else ''}")
        axes[0, j].set_ylabel("displacement (um)")
        axes[1, j].set_ylabel("model - measured (um)")
        axes[1, j].set_xlabel("time (s)")
        axes[0, j].legend(fontsize=8)
    fig.tight_layout()
    _atomic_savefig(fig, out / "fit.png", force)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6.5, 4))
    for r in results:
        h = r.history
        if len(h):
            ax.step(h[:, 0], h[:, 1] * 1e6, where="post", label=f"{r.method}: {r.wall_s:.2f} s")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("model evaluations")
    ax.set_ylabel("best fit RMS (um)")
    ax.set_title("convergence")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    _atomic_savefig(fig, out / "convergence.png", force)
    plt.close(fig)


def _targets(out: Path, methods: list[str]) -> list[Path]:
    return ([out / f"identified_{m}.toml" for m in methods]
            + [out / "fit.png", out / "convergence.png", out / "result.json"])


def _print_text(results):
    for r in results:
        print(f"{r.method} ({r.model}): fit RMS {r.fit_rms_m:.4g} m"
              + (f", validation RMS {r.validation_rms_m:.4g} m"
                 if r.validation_rms_m is not None else "")
              + f", {r.evaluations} evaluations, {r.wall_s:.2f} s, "
              + ("converged" if r.converged else "not converged"))
        for name in r.fitted:
            se = r.stderr.get(name)
            se_txt = "n/a" if se is None else f"{se:.3g}"
            flag = "  (not identifiable)" if name in r.not_identifiable else ""
            print(f"  {name:18s} {r.params[name]: .6g}  +- {se_txt}{flag}")
        for name, val in r.initial_state.items():
            print(f"  {name:18s} {val: .6g}  (initial state)")
        print(f"  {r.message}")


def run(args) -> int:
    from studio.cli import emit_json
    from studio.identify.data import load_record

    methods = ["lsq", "pso"] if args.method == "both" else [args.method]
    out = Path(args.out) if args.out else None
    if out is not None:
        if out.exists() and not out.is_dir():
            raise StudioError("--out must be a directory", where=str(out))
        check_out_dir(out)  # a file among its parents, or not writable
        # Refuse before minutes of fitting, not after.
        existing = [str(p) for p in _targets(out, methods) if p.exists()]
        if existing and not args.force:
            raise StudioError(f"output exists ({', '.join(Path(e).name for e in existing)}); "
                              "pass --force to overwrite", where=str(out))
    problem = load(args)
    train = dataclasses.replace(load_record(args.data), hold=args.hold)
    validation = (dataclasses.replace(load_record(args.validate), hold=args.hold)
                  if args.validate else None)
    results = identify(problem, train, validation, method=args.method, fit=args.fit,
                       model=args.model, seed=args.seed, max_iter=args.max_iter,
                       skip_s=args.skip, estimate_initial_state=args.estimate_initial_state,
                       progress=not args.json)
    payload = []
    for r in results:
        d = r.to_dict(history=False)
        item = {k: d[k] for k in _JSON_KEYS}
        if validation is None:
            item.pop("validation_rms_m")
        payload.append(item)
    if out is not None:
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StudioError(f"cannot create the output directory ({exc.strerror})",
                              where=str(out)) from None
        for r in results:
            write_text(out / f"identified_{r.method}.toml",
                              fragment_toml(r, problem, str(args.data)), force=args.force)
        _figures(results, problem, train, validation, args.skip, out, args.force)
        full = {"problem": problem.name, "data": str(args.data),
                "validate": str(args.validate) if args.validate else None,
                "skip_s": args.skip, "hold": args.hold,
                "estimate_initial_state": args.estimate_initial_state,
                "results": [r.to_dict() for r in results]}
        from studio.outputs import json_safe as _finite

        write_text(out / "result.json", json.dumps(_finite(full), indent=2) + "\n",
                          force=args.force)
    if args.json:
        emit_json(payload[0] if len(payload) == 1 else payload)
    else:
        _print_text(results)
        if out is not None:
            print(f"wrote {out}/")
    return 0
