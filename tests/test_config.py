"""Config loading and validation: every bad field gives a ConfigError naming it."""

import pytest

from nmpcgen.config import Config, from_dict, load_config
from nmpcgen.errors import ConfigError


def test_shipped_configs_load(configs_dir):
    a = load_config(configs_dir / "quad_paper.toml")
    b = load_config(configs_dir / "race_quad.toml")
    assert a.name == "quad" and a.ocp.N == 10 and a.airframe.max_thrust == 20.0
    assert abs(a.airframe.hover_thrust - 0.122625) < 1e-9
    assert b.name == "race" and b.ocp.rate_bound == (6.0, 6.0, 3.0) and b.residual.order == 2
    assert b.residual.n_in == 10 and b.residual.n_out == 6
    assert a.sha256() != b.sha256()
    assert a.sha256() == load_config(configs_dir / "quad_paper.toml").sha256()


BAD = [
    ({"bogus": 1}, "bogus"),
    ({"name": "Quad"}, "name"),
    ({"name": "int"}, "name"),
    ({"name": "a-b"}, "name"),
    ({"airframe": {"mass": -1}}, "airframe.mass"),
    ({"airframe": {"mass": "heavy"}}, "airframe.mass"),
    ({"airframe": {"inertia": [1, 2]}}, "airframe.inertia"),
    ({"airframe": {"inertia": [0.03, 0, 0.06]}}, "airframe.inertia[1]"),
    ({"airframe": {"max_thrust": 1.0}}, "airframe.max_thrust"),
    ({"airframe": {"wings": 2}}, "airframe.wings"),
    ({"ocp": {"N": 0}}, "ocp.N"),
    ({"ocp": {"N": 2.5}}, "ocp.N"),
    ({"ocp": {"N": True}}, "ocp.N"),
    ({"ocp": {"dt": 0}}, "ocp.dt"),
    ({"ocp": {"Q": [1] * 12}}, "ocp.Q"),
    ({"ocp": {"R": [0.1, 0.1, 0.1, 0]}}, "ocp.R[3]"),
    ({"ocp": {"Q": [1] * 12 + [float("nan")]}}, "ocp.Q[12]"),
    ({"ocp": {"u_min": [0, 0, 0, 1], "u_max": [1, 1, 1, 1]}}, "ocp.u_max[3]"),
    ({"ocp": {"rate_bound": [1, 1, -1]}}, "ocp.rate_bound[2]"),
    ({"residual": {"inputs": ["v_body", "speed"]}}, "residual.inputs[1]"),
    ({"residual": {"inputs": "v_body"}}, "residual.inputs"),
    ({"residual": {"outputs": []}}, "residual.outputs"),
    ({"residual": {"outputs": ["a_body", "a_world"]}}, "residual.outputs"),
    ({"residual": {"order": 3}}, "residual.order"),
    ({"qp": {"warm_start": "always"}}, "qp.warm_start"),
    ({"qp": {"presolve": True}}, "qp.presolve"),
    ({"qp": {"max_iter": 0}}, "qp.max_iter"),
    ({"ocp": []}, "ocp"),
]


@pytest.mark.parametrize("data,field", BAD, ids=[b[1] + f"#{i}" for i, b in enumerate(BAD)])
def test_bad_field_names_field(data, field):
    from matrix import record

    with pytest.raises(ConfigError) as e:
        from_dict(data)
    msg = str(e.value)
    record("bad config (listed)", field, field in msg)
    assert msg.startswith(field) or f" {field}" in msg or field in msg.split(":")[0], msg
    assert "expected" in msg or "unknown" in msg or "must" in msg or "cannot" in msg or "choose" in msg


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "quad"\n[ocp\nN = 3\n')
    with pytest.raises(ConfigError, match="bad.toml: malformed TOML"):
        load_config(bad)
    unk = tmp_path / "unk.toml"
    unk.write_text("[ocp]\nhorizon = 3\n")
    with pytest.raises(ConfigError, match=r"unk.toml: ocp.horizon: unknown key \(value 3\)"):
        load_config(unk)


def test_defaults_are_the_paper():
    c = Config()
    assert c.ocp.Q[0] == 10 and c.ocp.R == (0.1,) * 4 and c.ocp.dt == 0.1 and c.ocp.N == 10
