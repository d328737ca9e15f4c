import json
import re
import math

import pytest

import ripjax
from ripjax.params import FIELDS, ParamsError, load_params, params_to_dict, validate_params


def test_presets_validate_and_roundtrip(any_preset, tmp_path):
    d = params_to_dict(any_preset)
    assert tuple(d) == FIELDS
    f = tmp_path / "p.json"
    f.write_text(json.dumps(d))
    assert load_params(f) == any_preset


def test_toml_file(tmp_path):
    d = params_to_dict(ripjax.preset("rotpen"))
    f = tmp_path / "p.toml"
    f.write_text("\n".join(f"{k} = {v!r}" for k, v in d.items()))
    assert load_params(f) == ripjax.preset("rotpen")


def test_qube2_courseware_values_are_the_published_ones():
    p = ripjax.preset("qube2-courseware")
    assert (p.R_m, p.k_t, p.k_m, p.K_g, p.m_a, p.l_a, p.m_p, p.l_p, p.V_max) == (
        8.4, 0.042, 0.042, 1.0, 0.095, 0.085, 0.024, 0.129, 10.0
    )
    assert p.l_1 == pytest.approx(0.129 / 2)


def test_rotpen_values_are_the_published_ones():
    p = ripjax.preset("rotpen")
    assert (p.R_m, p.k_t, p.k_m, p.K_g, p.eta_g, p.eta_m) == (2.6, 7.68e-3, 7.68e-3, 70.0, 0.90, 0.69)
    assert (p.m_p, p.l_p, p.m_a, p.l_a) == (0.127, 0.337, 0.257, 0.216)


def _base():
    return params_to_dict(ripjax.preset("qube2"))


@pytest.mark.parametrize(
    "field, value, words",
    [
        ("m_p", -0.1, "'m_p' must be > 0"),
        ("J_a", 0.0, "'J_a' must be > 0"),
        ("b_p", -1e-3, "'b_p' must be >= 0"),
        ("eta_g", 1.5, "'eta_g' must be in (0, 1]"),
        ("l_1", 0.2, "'l_1' must be <= l_p"),
        ("V_max", math.inf, "'V_max' must be finite"),
        ("g", math.nan, "'g' must be finite"),
        ("R_m", "8.4", "'R_m' must be a real number"),
        ("k_t", True, "'k_t' must be a real number"),
    ],
)
def test_bad_values_are_refused_naming_the_field(field, value, words):
    d = _base()
    d[field] = value
    with pytest.raises(ParamsError, match=words.replace("(", r"\(").replace(")", r"\)").replace("]", r"\]")):
        validate_params(d)


def test_missing_and_unknown_fields():
    d = _base()
    del d["b_a"]
    with pytest.raises(ParamsError, match="missing field 'b_a'"):
        validate_params(d)
    d = _base()
    d["mass"] = 1.0
    with pytest.raises(ParamsError, match="unknown field 'mass'"):
        validate_params(d)


def test_bad_file(tmp_path):
    f = tmp_path / "p.json"
    f.write_text("{not json")
    with pytest.raises(ParamsError, match="not valid"):
        load_params(f)
    with pytest.raises(ParamsError, match="cannot read"):
        load_params(tmp_path / "missing.json")
    # one reader for every input file: the syntax error's line and column, in one line
    t = tmp_path / "p.toml"
    t.write_text("m_p = 0.1\nl_p = = 2\n")
    for path, kind in ((f, "JSON"), (t, "TOML")):
        with pytest.raises(ParamsError) as e:
            load_params(path)
        msg = str(e.value)
        assert msg.startswith(f"{path}: not valid {kind}") and "line" in msg and "\n" not in msg
    assert "line 2" in msg
    f.write_text("[1, 2]")
    with pytest.raises(ParamsError, match="expected a table"):
        load_params(f)


def test_unknown_preset():
    with pytest.raises(ParamsError, match="unknown preset 'nope'"):
        ripjax.preset("nope")


def test_rig_effect_fields_are_optional_and_validated(qube2):
    d = params_to_dict(qube2)
    for f in ("c_p", "c_a", "omega_c", "V_off", "delay"):
        d.pop(f)
    p = validate_params(d)  # a parameter file written before these fields still loads
    assert (p.c_p, p.c_a, p.V_off, p.delay) == (0.0, 0.0, 0.0, 0.0) and p.omega_c > 0
    for field, bad, words in [("c_p", -1e-3, ">= 0"), ("omega_c", 0.0, "> 0"), ("delay", -0.001, "[0, 1] s"),
                              ("V_off", 1e4, "[-1000, 1000]")]:
        with pytest.raises(ParamsError, match=rf"'{field}'.*{re.escape(words)}"):
            validate_params({**d, field: bad})
