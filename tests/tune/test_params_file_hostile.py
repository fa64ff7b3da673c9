"""Hostile parameters files: every malformed, out-of-domain or foreign file is refused by
``load_params`` with a one-line StudioError naming the file and the key; the CLI exits 2 without
a traceback; a file written by ``studio tune --out`` still loads and simulates unchanged."""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from studio.cli import main
from studio.controllers.registry import build_controller, controller_class
from studio.errors import StudioError
from studio.problem import load_problem
from studio.tune.params_file import FORMAT, load_params

ROOT = Path(__file__).resolve().parents[2]
TINY = str(ROOT / "problems" / "tiny.toml")
THESIS = str(ROOT / "problems" / "thesis.toml")


# -- fixtures ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny():
    return load_problem(TINY)


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    """A file written by ``studio tune ff-pid --out`` (one short iteration), as text."""
    out = tmp_path_factory.mktemp("tuned") / "ff-pid.json"
    code = main(["tune", "ff-pid", "-p", TINY, "--max-iter", "1", "--horizon-s", "0.05",
                 "--out", str(out), "--json"])
    assert code == 0
    return out.read_text(encoding="utf-8")


def default_doc(problem, name: str, **options) -> dict:
    """A valid document holding the defaults of ``name`` for ``problem``."""
    ctrl = build_controller(problem, name, None, **options)
    return {"format": FORMAT, "controller": name, "options": dict(options),
            "params": dict(ctrl.params), "problem": problem.name,
            "problem_sha256": problem.sha256, "result": {}}


def write(path: Path, doc) -> Path:
    """``doc`` as JSON (NaN and Infinity as Python's json writes them), or bytes / text as is."""
    if isinstance(doc, bytes):
        path.write_bytes(doc)
    else:
        path.write_text(doc if isinstance(doc, str) else json.dumps(doc), encoding="utf-8")
    return path


def refused(path, controller, problem, *fragments, **kw) -> str:
    """Load ``path``; assert a one-line StudioError naming the file and ``fragments``."""
    if problem is not None:
        kw["problem"] = problem
    with pytest.raises(StudioError) as err:
        load_params(path, controller, **kw)
    msg = str(err.value)
    assert "\n" not in msg and str(path) in msg, msg
    for f in fragments:
        assert f in msg, msg
    return msg


# -- a valid file -----------------------------------------------------------------------------
def test_tuned_file_loads_unchanged(tmp_path, tiny, tuned):
    path = write(tmp_path / "p.json", tuned)
    doc = load_params(path, "ff-pid", tiny)
    assert doc == json.loads(tuned)
    ctrl = build_controller(tiny, "ff-pid", doc["params"], **doc["options"])
    assert ctrl.param_problems(ctrl.params) == []


def test_tuned_file_simulates_as_before(tmp_path, tiny, tuned, capsys):
    """The CLI's closed loop with the file equals the loop built from the raw JSON."""
    from studio.commands.simulate import run_simulation, simulation_summary

    path = write(tmp_path / "p.json", tuned)
    assert main(["simulate", "-p", TINY, "--controller", "ff-pid", "--params", str(path),
                 "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    raw = json.loads(tuned)
    ctrl = build_controller(tiny, "ff-pid", raw["params"], **raw["options"])
    direct = simulation_summary(run_simulation(tiny, ctrl), tiny)
    for key in ("rms_m", "pp_m", "u_min_V", "u_max_V", "x_min_m", "x_max_m"):
        assert summary[key] == direct[key], key


@pytest.mark.parametrize("name, options", [
    ("ff", {}), ("ff-pid", {"anti_windup": False}), ("pid", {"derivative_on": "error"}),
    ("imc", {"filter_order": 3, "filter": "slow-pole"}), ("imc2dof", {"filter_order": 2}),
    ("mimc", {"filter_order": 4, "double_reference": False}),
    ("imc2dof-filter", {"filter_order": 2}),
    ("fuzzy", {"mode": "incremental", "defuzzify": "COG", "n_grid": 25}), ("static-inverse", {}),
    ("open-loop", {}),
])
def test_defaults_of_every_controller_are_admissible(tmp_path, tiny, name, options):
    doc = default_doc(tiny, name, **options)
    assert load_params(write(tmp_path / "p.json", doc), name, tiny) == doc


@pytest.mark.parametrize("name, key, value", [
    ("ff-pid", "td_s", 0.0),          # a PI: the filtered derivative is exactly 0
    ("fuzzy", "ki_V_per_m_s", 0.0),   # no integral channel (the default)
    ("ff-pid", "kp_V_per_m", 2e9),    # beyond the tuner's range, still a valid gain
    ("ff-pid", "n_filter", 10),       # an integer is a number
])
def test_boundary_values_accepted(tmp_path, tiny, name, key, value):
    doc = default_doc(tiny, name)
    doc["params"][key] = value
    load_params(write(tmp_path / "p.json", doc), name, tiny)


# -- the reported cases and more --------------------------------------------------------------
HUGE_INT = "1" + "0" * 400  # a JSON integer no float can hold


@pytest.mark.parametrize("key, text, fragment", [
    ("kp_V_per_m", "NaN", "finite"),
    ("kp_V_per_m", "Infinity", "finite"),
    ("kp_V_per_m", "-Infinity", "finite"),
    ("kp_V_per_m", "1e400", "finite"),
    ("kp_V_per_m", HUGE_INT, "finite"),
    ("kp_V_per_m", "0", "> 0"),
    ("kp_V_per_m", "-1e8", "> 0"),
    ("ti_s", "0.0", "> 0"),
    ("td_s", "-1e-6", ">= 0"),
    ("tt_s", "1e-5", "back-calculation"),
    ("n_filter", "0", "> 0"),
    ("ff_M_kg", "0", "> 0"),
    ("ff_T_N_per_V", "-0.0468", "> 0"),
    ("ff_a2_per_m2", "-1", "Dahl coefficients"),
    ("kp_V_per_m", '"1e8"', "must be numbers"),
    ("kp_V_per_m", "true", "must be numbers"),
    ("kp_V_per_m", "null", "must be numbers"),
    ("kp_V_per_m", "[1e8]", "must be numbers"),
    ("kp_V_per_m", '{"v": 1e8}', "must be numbers"),
])
def test_bad_values_refused(tmp_path, tiny, key, text, fragment):
    doc = default_doc(tiny, "ff-pid")
    doc["params"][key] = "@"
    path = write(tmp_path / "p.json", json.dumps(doc).replace('"@"', text))
    refused(path, "ff-pid", tiny, f"params.{key}", fragment)


def test_nan_refused_without_a_problem(tmp_path, tiny):
    doc = default_doc(tiny, "imc", filter_order=2)
    doc["params"]["lambda_s"] = math.nan
    refused(write(tmp_path / "p.json", doc), "imc", None, "params.lambda_s", "finite")


@pytest.mark.parametrize("mutate, fragment", [
    (lambda d: d["params"].pop("ti_s"), "params.ti_s: missing parameter"),
    (lambda d: d["params"].pop("ff_b0_N"), "params.ff_b0_N: missing parameter"),
    (lambda d: d["params"].update(zzz_s=1.0), "params.zzz_s: unknown parameter"),
    (lambda d: d["params"].update({"a\nb": 1.0}), "params.'a\\nb': unknown parameter"),
    (lambda d: d["options"].update(zzz=1), "options.zzz: unknown option"),
    (lambda d: d["options"].update(feedforward=None), "options.feedforward: unknown option"),
    (lambda d: d["options"].update(anti_windup=1), "options.anti_windup: expected true"),
    (lambda d: d["options"].update(derivative_on="both"), "options.derivative_on: expected one"),
    (lambda d: d.update(zzz=1), "p.json: zzz: unknown key"),
    (lambda d: d.update(params=[1.0]), "params: missing or malformed"),
    (lambda d: d.update(options=None), "options: missing or malformed"),
    (lambda d: d.update(result="x"), "result: malformed"),
    (lambda d: d.update(problem=7), "problem: malformed"),
    (lambda d: d.update(controller="lqr"), "controller: unknown controller"),
    (lambda d: d.update(controller="imc"), "controller: parameters are for controller 'imc'"),
    (lambda d: d.update(format="piezo-studio/controller-params/2"), "format"),
])
def test_bad_structure_refused(tmp_path, tiny, mutate, fragment):
    doc = default_doc(tiny, "ff-pid")
    mutate(doc)
    refused(write(tmp_path / "p.json", doc), "ff-pid", tiny, fragment)


@pytest.mark.parametrize("name, options, fragment", [
    ("imc", {"filter_order": 1}, "options.filter_order: expected an integer from 2 to 8"),
    ("imc", {"filter_order": 10 ** 9}, "options.filter_order"),
    ("imc", {"filter_order": 2.0}, "options.filter_order"),
    ("imc", {"filter_order": "3"}, "options.filter_order"),
    ("imc", {"filter_order": True}, "options.filter_order"),
    ("imc", {"filter_order": 2, "filter": "highpass"}, "options.filter: expected one of"),
    ("imc", {"filter_order": 2, "filter": "slow-pole"}, "options: imc: filter_order=2"),
    ("mimc", {"filter": "lowpass"}, "options.filter: unknown option"),
    ("fuzzy", {"n_grid": 10 ** 6}, "options.n_grid"),
    ("fuzzy", {"defuzzify": "mom", "n_grid": 11}, "options: fuzzy: n_grid"),
    ("fuzzy", {"mode": "relative"}, "options.mode"),
    ("ff", {"hold": "linear"}, "options.hold"),
    ("open-loop", {"hold": "none"}, "it takes none"),
])
def test_bad_options_refused(tmp_path, tiny, name, options, fragment):
    doc = default_doc(tiny, name)
    doc["options"] = options
    refused(write(tmp_path / "p.json", doc), name, tiny, fragment)


@pytest.mark.parametrize("name, key, value, fragment", [
    ("imc", "lambda_s", -1e-3, "> 0"),
    ("mimc", "lambda_s", 0.0, "> 0"),
    ("imc2dof", "ff_K_N_per_m", -1.0, "> 0"),
    ("fuzzy", "e_pm_m", 0.0, "> 0"),
    ("fuzzy", "du_pl_V", -8.0, "> 0"),
    ("fuzzy", "ki_V_per_m_s", -1.0, ">= 0"),
    ("static-inverse", "T_N_per_V", 0.0, "> 0"),
])
def test_domains_of_other_controllers(tmp_path, tiny, name, key, value, fragment):
    doc = default_doc(tiny, name)
    doc["params"][key] = value
    refused(write(tmp_path / "p.json", doc), name, tiny, f"params.{key}", fragment)


@pytest.mark.parametrize("content, fragment", [
    ('{"\u00e9": 1}'.encode("latin-1"), "not UTF-8 text (byte 0xe9"),
    (bytes(range(256)), "not UTF-8 text"),
    (b"\xef\xbb\xbf{}", "not valid JSON"),          # a byte-order mark
    (b"", "not valid JSON"),
    (b"[" * 100000, "not valid JSON"),              # nested beyond the parser's recursion
    (b'{"format": 1, "format": 2}', "the key 'format' appears twice"),
    (b"[]", "format"),
    (b'"piezo"', "format"),
])
def test_bad_files_refused(tmp_path, content, fragment):
    refused(write(tmp_path / "p.json", content), "ff-pid", None, fragment)


def test_directory_and_missing_file(tmp_path, tiny):
    refused(tmp_path, None, tiny, "no such parameters file")
    refused(tmp_path / "none.json", None, tiny, "no such parameters file")


# -- the problem ------------------------------------------------------------------------------
@pytest.mark.parametrize("mutate, fragment", [
    (lambda d: d.update(problem_sha256="ab" * 32), "problem_sha256: tuned for problem 'tiny' with"
     " sha256 abababababababab..."),
    (lambda d: d.update(problem="thesis"), "problem: tuned for problem 'thesis'"),
    (lambda d: d.pop("problem_sha256"), "problem_sha256: the file does not say"),
    (lambda d: d.pop("problem"), "problem: the file does not say"),
    (lambda d: d.update(problem_sha256=""), "problem_sha256: the file does not say"),
])
def test_other_problem_refused_unless_any_problem(tmp_path, tiny, mutate, fragment):
    doc = default_doc(tiny, "ff-pid")
    mutate(doc)
    path = write(tmp_path / "p.json", doc)
    msg = refused(path, "ff-pid", tiny, fragment, "--any-problem")
    assert tiny.sha256[:16] in msg or "does not say" in msg
    assert load_params(path, "ff-pid", tiny, any_problem=True) == doc


def test_any_problem_still_checks_the_parameters(tmp_path, tiny):
    doc = default_doc(load_problem(THESIS), "ff-pid")
    doc["params"]["kp_V_per_m"] = -1.0
    refused(write(tmp_path / "p.json", doc), "ff-pid", tiny, "params.kp_V_per_m", "> 0",
            any_problem=True)


def test_problem_without_file_matched_by_name(tmp_path, small_problem):
    doc = default_doc(small_problem, "imc", filter_order=2)
    doc["problem_sha256"] = "ab" * 32
    load_params(write(tmp_path / "p.json", doc), "imc", small_problem)
    doc["problem"] = "tiny"
    refused(write(tmp_path / "p.json", doc), "imc", small_problem,
            "problem: tuned for problem 'tiny'")


# -- declarations agree with the constructors -------------------------------------------------
def test_option_domains_are_constructor_keywords():
    import inspect

    from studio.controllers.registry import CONTROLLERS

    for name in CONTROLLERS:
        cls = controller_class(name)
        accepted = set(inspect.signature(cls.__init__).parameters) - {
            "self", "context", "params", "feedforward", "base"}  # objects: never recorded
        mapped = {"filter_order"} if name == "imc2dof-filter" else set()  # by make_controller
        assert set(cls.option_domains) == accepted | mapped, name


# -- the command line -------------------------------------------------------------------------
def _one_line_exit_2(capsys, argv, *fragments):
    """``main(argv)`` exits 2 with one error line (besides compare's "[i/n] name" progress)."""
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2, err
    lines = [line for line in err.strip().splitlines() if not line.startswith("[")]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(f"studio {argv[0]}: error: "), err
    for f in fragments:
        assert f in err, err


def test_cli_refuses_hostile_files(tmp_path, tiny, capsys):
    doc = default_doc(tiny, "ff-pid")
    doc["params"]["kp_V_per_m"] = math.nan
    nan = write(tmp_path / "nan.json", doc)
    _one_line_exit_2(capsys, ["simulate", "-p", TINY, "--controller", "ff-pid", "--params",
                              str(nan)], f"{nan}: params.kp_V_per_m")
    doc["params"]["kp_V_per_m"] = 0.0
    zero = write(tmp_path / "zero.json", doc)
    _one_line_exit_2(capsys, ["codegen", "ff-pid", "-p", TINY, "--params", str(zero), "--out",
                              str(tmp_path / "c")], f"{zero}: params.kp_V_per_m", "> 0")
    assert not (tmp_path / "c").exists()
    latin = write(tmp_path / "latin.json", '{"\u00e9": 1}'.encode("latin-1"))
    _one_line_exit_2(capsys, ["simulate", "-p", TINY, "--controller", "ff-pid", "--params",
                              str(latin)], "not UTF-8")
    opt = default_doc(tiny, "ff-pid")
    opt["options"] = {"zzz": 1}
    opt_path = write(tmp_path / "opt.json", opt)
    _one_line_exit_2(capsys, ["simulate", "-p", TINY, "--controller", "ff-pid", "--params",
                              str(opt_path)], "options.zzz")
    bad_dir = tmp_path / "dir"
    bad_dir.mkdir()
    ff = default_doc(tiny, "ff")
    ff["params"]["M_kg"] = -1.0
    write(bad_dir / "ff.json", ff)
    _one_line_exit_2(capsys, ["compare", "-p", TINY, "--controllers", "ff", "--params-dir",
                              str(bad_dir)], "ff.json: params.M_kg", "> 0")


def test_cli_other_problem_needs_any_problem(tmp_path, capsys):
    thesis = load_problem(THESIS)
    path = write(tmp_path / "imc.json", default_doc(thesis, "imc", filter_order=2))
    argv = ["codegen", "imc", "-p", TINY, "--params", str(path), "--out", str(tmp_path / "c")]
    _one_line_exit_2(capsys, argv, "tuned for problem 'thesis'", thesis.sha256[:16],
                     "--any-problem")
    assert main(argv + ["--any-problem"]) == 0
    assert main(argv + ["--force"]) == 0  # the override of every refusal implies it
    capsys.readouterr()


# -- property: anything load_params returns is admissible ------------------------------------
EDGES = (0, -1, 1, 0.0, -0.0, 1e-320, 1e300, -1e300, 10 ** 400, -(10 ** 400), math.nan,
         math.inf, -math.inf, "", "1e8", "NaN")
JSONISH = st.recursive(
    st.none() | st.booleans() | st.sampled_from(EDGES) | st.integers(-10 ** 6, 10 ** 6)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner,
                                                                max_size=3),
    max_leaves=6)
SECTIONS = ("params", "options", None)


@st.composite
def mutated(draw, docs):
    """``(content, controller)``: a document of ``docs`` after up to three random edits, as
    bytes (sometimes cut and followed by random bytes, or only random bytes), and the
    controller it was made for."""
    doc = json.loads(json.dumps(draw(st.sampled_from(docs))))
    name = doc["controller"]
    if draw(st.integers(0, 9)) == 0:
        return draw(st.binary(max_size=64)), name
    for _ in range(draw(st.integers(0, 3))):
        section = draw(st.sampled_from(SECTIONS))
        target = doc if section is None or not isinstance(doc.get(section), dict) \
            else doc[section]
        keys = sorted(target)
        op = draw(st.sampled_from(("set", "delete", "add", "scale")))
        if op == "add" or not keys:
            target[draw(st.text(max_size=8))] = draw(JSONISH)
            continue
        key = draw(st.sampled_from(keys))
        if op == "delete":
            del target[key]
        elif op == "scale" and isinstance(target[key], (int, float)):
            target[key] = target[key] * draw(st.sampled_from((-1, 0, 1e300, 1e-300, 0.5, 2)))
        else:
            target[key] = draw(JSONISH)
    text = json.dumps(doc)
    if draw(st.booleans()) and draw(st.booleans()):
        cut = draw(st.integers(0, len(text)))
        return text[:cut].encode("utf-8") + draw(st.binary(max_size=4)), name
    return text.encode("utf-8"), name


def _base_docs():
    tiny = load_problem(TINY)
    return tiny, [default_doc(tiny, "ff-pid"), default_doc(tiny, "imc", filter_order=3),
                  default_doc(tiny, "fuzzy"), default_doc(tiny, "mimc", filter_order=2)]


TINY_PROBLEM, BASE_DOCS = _base_docs()
SCRATCH = Path(tempfile.mkdtemp(prefix="studio-params-"))


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(made=mutated(BASE_DOCS), asked=st.sampled_from(["none", "same", "same", "imc"]))
def test_loaded_documents_are_admissible_or_refused(made, asked):
    content, made_for = made
    expect = {"none": None, "same": made_for, "imc": "imc"}[asked]
    path = SCRATCH / "p.json"
    path.write_bytes(content)
    try:
        doc = load_params(path, expect, TINY_PROBLEM)
    except StudioError as err:
        assert "\n" not in str(err) and str(path) in str(err)
        return
    name = doc["controller"]
    assert expect in (None, name)
    assert doc["problem"] == TINY_PROBLEM.name and doc["problem_sha256"] == TINY_PROBLEM.sha256
    ctrl = build_controller(TINY_PROBLEM, name, doc["params"], **doc["options"])
    assert sorted(doc["params"]) == sorted(ctrl.param_names)
    for v in doc["params"].values():
        assert isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    assert ctrl.param_problems(ctrl.params) == []
