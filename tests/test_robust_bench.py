"""`nmpcgen bench robust`: the matrix runner's criteria on short flights."""

import numpy as np

import nmpcgen
from nmpcgen.bench import robust
from nmpcgen.config import RobustConfig, load_config

from conftest import ROOT


def test_runner_reports_a_hover_step_and_catches_a_lost_vehicle(tmp_path):
    cfg = load_config(ROOT / "configs" / "quad_paper.toml")
    solver = nmpcgen.load(nmpcgen.build(cfg, None, out_dir=tmp_path / "quad"))
    ok = robust.fly_case(solver, cfg, robust.cases(names=["step_x_1m"])[0])
    assert ok.success, ok.reason
    assert 0.3 < ok.time_to_target_s < 3.0 and 5.0 < ok.max_tilt_deg < robust.tilt_limit(cfg)
    assert abs(ok.max_error_m - 1.0) < 1e-9 and ok.bad_commands == 0
    # upside down at rest, without the [robust] safeguards: the plan keeps the thrust at zero and the
    # vehicle falls (the criteria catch it)
    plain = cfg.replace(name="plainquad", robust=RobustConfig(**robust.PLAIN))
    bare = nmpcgen.load(nmpcgen.build(plain, None, out_dir=tmp_path / "plain"))
    lost = robust.fly_case(bare, plain, robust.cases(names=["tilt_180"])[0])
    assert not lost.success and lost.max_error_m > 5.0 and "never within" in lost.reason


def test_case_names_are_checked():
    import pytest

    with pytest.raises(nmpcgen.ConfigError, match="unknown case"):
        robust.cases(names=["step_x_3m"])
    assert [c.name for c in robust.cases(quick=True)] == list(robust.QUICK)
    assert np.isclose(robust.tilt_deg(robust.state(q=robust.quat_axis_angle((1, 0, 0), 2.0))), np.degrees(2.0))


def test_tilt_limit_is_the_configs_tilt_constraint():
    from nmpcgen.config import from_dict

    assert robust.tilt_limit(from_dict({})) == robust.DEFAULT_TILT_LIMIT_DEG
    cfg = from_dict({"constraints": [{"kind": "tilt", "max_deg": 60.0}]})
    assert robust.tilt_limit(cfg) == 60.0


def test_runner_flies_a_ctbr_config_through_its_own_plant(tmp_path):
    """A quadrotor_ctbr config: the runner's plant is the body-rate loop and the hover rows hold the
    model's rest input (collective thrust, zero rates), so a waypoint step is flown as for the
    rotor-thrust model."""
    cfg = load_config(ROOT / "configs" / "quad_ctbr.toml")
    solver = nmpcgen.load(nmpcgen.build(cfg, None, out_dir=tmp_path / "ctbr"))
    r = robust.fly_case(solver, cfg, robust.cases(names=["step_x_2m"])[0])
    assert r.success, r.reason
    assert r.bad_commands == 0 and r.max_tilt_deg < 60.0
