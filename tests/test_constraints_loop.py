"""Closed loop with constraints in the simplified simulator (drag and noise on): a tilt limit on
the 12 m/s circle, a sphere across a straight reference, an altitude floor under a dipping
reference.  Each test prints the figures it asserts."""

import numpy as np

import nmpcgen
from nmpcgen.lab import trajectories as tr
from nmpcgen.config import Config, OcpConfig
from nmpcgen.bench.robust import tilt_deg
from nmpcgen.lab.experiment import command_alternation as alternation
from nmpcgen.lab.experiment import fly
from nmpcgen.lab.sim import SimplifiedSim


class Smooth(tr.Trajectory):
    """From p0 to p1 and (with ``back``) back again, each leg a C4 polynomial blend of ``leg`` s."""

    def __init__(self, p0, p1, leg: float, back: bool = False, hold: float = 1.0):
        self.p0, self.p1, self.leg, self.back, self.hold = np.asarray(p0, float), np.asarray(p1, float), leg, back, hold
        super().__init__((2 * leg if back else leg) + hold, None)
        # s(tau) = tau^5 (126 - 420 tau + 540 tau^2 - 315 tau^3 + 70 tau^4): s^(1..4) = 0 at both ends
        self._s = np.polynomial.Polynomial([0, 0, 0, 0, 0, 126, -420, 540, -315, 70])

    def _flat(self, t):
        d = np.zeros((5, len(t), 3))
        for i, ti in enumerate(t):
            a, b, tau = self.p0, self.p1, ti / self.leg
            if self.back and tau > 1.0:
                a, b, tau = self.p1, self.p0, tau - 1.0
            tau = min(tau, 1.0)
            for order in range(5):
                d[order, i] = (self._s.deriv(order)(tau) if order else self._s(tau)) / self.leg**order * (b - a)
            d[0, i] += a
        return d


def test_tilt_limit_on_the_12_m_s_circle(tmp_path):
    traj = tr.circle(v_max=12.0)
    free = nmpcgen.load(nmpcgen.build(Config(name="cfree"), out_dir=tmp_path / "cfree"))
    cfg = Config(
        name="ctilt30", constraints=[{"kind": "tilt", "max_deg": 30.0}], ocp=OcpConfig(rate_bound=(2.0, 2.0, 2.0))
    )
    lim = nmpcgen.load(nmpcgen.build(cfg, out_dir=tmp_path / "ctilt30"))
    fu = fly(free, SimplifiedSim(seed=3), traj)
    fc = fly(lim, SimplifiedSim(seed=3), traj)
    print(
        f"\n  12 m/s circle: unconstrained max tilt {tilt_deg(fu.x).max():.1f} deg, mean error "
        f"{fu.mean_error:.3f} m; tilt <= 30 deg: max tilt {tilt_deg(fc.x).max():.2f} deg, mean error "
        f"{fc.mean_error:.3f} m (RMSE {fc.rmse:.3f}), failures {fc.failures}; command alternation "
        f"{alternation(fc.u):.2f} (unconstrained {alternation(fu.u):.2f})"
    )
    assert tilt_deg(fu.x).max() > 40.0  # the limit matters on this track
    assert tilt_deg(fc.x).max() <= 30.5
    assert alternation(fc.u) < 1.0  # [robust] iterate_step: no period-2 command where the limit binds
    assert fc.failures == 0
    assert fc.mean_error < 10 * fu.mean_error + 2.0  # degrades, but still follows the track


def test_tilt_limit_alone_between_nodes_on_the_12_m_s_circle(tmp_path):
    """The 30 deg limit without a rate bound: at the nodes only the attitude swings past it between
    them (30.74 deg flown when measured); with ``between = 1`` (the interval midpoints too) it holds."""
    cfg = Config(name="ctiltb", constraints=[{"kind": "tilt", "max_deg": 30.0, "between": 1}])
    s = nmpcgen.load(nmpcgen.build(cfg, out_dir=tmp_path / "ctiltb"))
    f = fly(s, SimplifiedSim(seed=3), tr.circle(v_max=12.0))
    print(
        f"\n  12 m/s circle, tilt <= 30 deg alone, between = 1: max tilt {tilt_deg(f.x).max():.2f} deg, mean error "
        f"{f.mean_error:.3f} m, failures {f.failures}, command alternation {alternation(f.u):.2f}"
    )
    assert tilt_deg(f.x).max() <= 30.5
    assert f.failures == 0
    assert alternation(f.u) < 1.0


def test_sphere_across_a_straight_reference(tmp_path):
    centre = np.array([0.0, 0.05, 1.0])
    cfg = Config(name="csph", constraints=[{"kind": "sphere", "centre": centre.tolist(), "radius": 1.0}])
    s = nmpcgen.load(nmpcgen.build(cfg, out_dir=tmp_path / "csph"))
    traj = Smooth((-3.0, 0.0, 1.0), (3.0, 0.0, 1.0), leg=6.0, hold=2.0)
    f = fly(s, SimplifiedSim(seed=4), traj)
    clear = np.linalg.norm(f.x[:, 0:3] - centre, axis=1)
    print(
        f"\n  straight line through a 1 m sphere: min clearance {clear.min():.4f} m, final error "
        f"{f.position_error[-1]:.4f} m, failures {f.failures}"
    )
    assert clear.min() >= 1.0 - 0.02
    assert f.position_error[-1] < 0.05  # back on the reference
    assert f.failures == 0


def test_altitude_floor_under_a_dipping_reference(tmp_path):
    cfg = Config(name="cfloor", constraints=[{"kind": "state", "states": ["pz"], "min": 0.5, "name": "floor"}])
    s = nmpcgen.load(nmpcgen.build(cfg, out_dir=tmp_path / "cfloor"))
    traj = Smooth((0.0, 0.0, 1.0), (2.0, 0.0, 0.1), leg=2.5, back=True)
    f = fly(s, SimplifiedSim(seed=5), traj)
    print(
        f"\n  floor 0.5 m, reference down to 0.1 m: min flown altitude {f.x[:, 2].min():.4f} m, "
        f"min reference {f.x_ref[:, 2].min():.3f} m, failures {f.failures}"
    )
    assert f.x_ref[:, 2].min() < 0.2
    assert f.x[:, 2].min() >= 0.5 - 0.01
    assert f.failures == 0


def test_waypoint_step_with_a_floor_that_never_binds(tmp_path):
    """Hover to a hover 2 m away with a floor far below: the rows make the iterate take 0.4 of each
    step ([robust] iterate_step = "auto"), which must not cost the step its speed or smoothness (0.84 s
    to within 10 cm when measured, 0.82 s with full steps)."""
    cfg = Config(name="cwp", constraints=[{"kind": "state", "states": ["pz"], "min": [-50.0], "name": "floor"}])
    s = nmpcgen.load(nmpcgen.build(cfg, out_dir=tmp_path / "cwp"), raise_on_error=False)
    assert s.manifest["iterate_step"] < 1.0
    x = np.zeros(13)
    x[2], x[3] = 1.0, 1.0
    target = np.array([2.0, 0.0, 1.0])
    yref = np.zeros((s.N + 1, 17))
    yref[:, 0:3], yref[:, 3] = target, 1.0
    plant, s_in, us, fails = SimplifiedSim(seed=1), None, [], 0
    s.reset(x)
    for k in range(150):
        u = s.step(x, yref)
        fails += s.last_status != 0
        us.append(u)
        x = plant.step(x, u, 0.02)
        if s_in is None and np.linalg.norm(x[0:3] - target) < 0.1:
            s_in = (k + 1) * 0.02
    us = np.array(us)
    print(
        f"\n  2 m step, floor at -50 m: within 10 cm after {s_in} s, final error "
        f"{np.linalg.norm(x[0:3] - target):.4f} m, alternation {alternation(us):.2f}, failures {fails}"
    )
    assert fails == 0 and s_in is not None and s_in <= 1.0
    assert np.linalg.norm(x[0:3] - target) < 0.01
    assert alternation(us) < 1.0
