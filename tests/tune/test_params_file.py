"""Parameter files: round trip, and one-line errors for malformed files."""

import json

import pytest

from studio.errors import StudioError
from studio.tune.params_file import FORMAT, load_params


def _write(tmp_path, doc):
    p = tmp_path / "p.json"
    p.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return p


def test_round_trip(tmp_path):
    doc = {"format": FORMAT, "controller": "imc", "options": {"filter_order": 2},
           "params": {"lambda_s": 1e-3}}
    got = load_params(_write(tmp_path, doc), "imc")
    assert got["params"] == {"lambda_s": 1e-3} and got["options"] == {"filter_order": 2}


@pytest.mark.parametrize("doc, where", [
    ("{not json", "p.json"),
    ({"format": "other"}, "format"),
    ({"format": FORMAT, "controller": "imc", "options": {}, "params": {"lambda_s": "x"}},
     "params.lambda_s"),
    ({"format": FORMAT, "controller": "imc", "params": {}}, "options"),
    ({"format": FORMAT, "controller": "ff", "options": {}, "params": {}}, "controller"),
])
def test_malformed_files_give_one_line_errors(tmp_path, doc, where):
    with pytest.raises(StudioError) as err:
        load_params(_write(tmp_path, doc), "imc")
    msg = str(err.value)
    assert "\n" not in msg and where in msg and "p.json" in msg


def test_missing_file(tmp_path):
    with pytest.raises(StudioError, match="no such parameters file"):
        load_params(tmp_path / "none.json")
