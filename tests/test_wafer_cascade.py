"""The cascade: recipes, the steady-state shortcut against a full simulation, factories, the layering rule."""

import ast
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import mimo_cmp.wafer as wafer_pkg
from mimo_cmp.registry import design_head, make
from mimo_cmp.plants.params import Plant
from mimo_cmp.sim.scenario import schedule_value
from mimo_cmp.units import psi_to_kpa
from mimo_cmp.wafer import cascade as cc
from mimo_cmp.wafer import r2r

P1 = psi_to_kpa(np.array([1.5, 1.5, 1.45, 1.4]))
P2 = psi_to_kpa(np.array([1.7, 1.6, 1.45, 1.3]))


def test_planned_dose_is_the_integral_of_the_schedule():
    rc = cc.short_polish().recipe(P1)
    t, sp = rc.schedule()
    dt = 1e-4
    tt = np.arange(0.0, rc.duration_s, dt)
    numeric = dt * schedule_value(t, sp, tt, dt).sum(axis=0)
    np.testing.assert_allclose(rc.planned_dose(), numeric, rtol=1e-6)
    np.testing.assert_allclose(rc.planned_dose(), rc.dose_weights() @ rc.pressures_kpa, rtol=1e-14)
    n = rc.ramp_steps
    w = rc.dose_weights()
    assert w[0] == pytest.approx(6.0 + 0.5 * (n + 1) / (2 * n)) and w[1] == pytest.approx(6.0 + 0.5 * (n - 1) / (2 * n))
    kinds = [x["kind"] for x in rc.windows()]
    assert kinds == ["ramp_up", "change 1->2", "ramp_down"]


def test_recipe_checks():
    with pytest.raises(ValueError, match="shorter than its transient window"):
        cc.Recipe(P1, [0.5]).windows()
    with pytest.raises(ValueError, match="pressures_kpa"):
        cc.Recipe(np.ones((2, 3)), [1.0, 1.0])
    with pytest.raises(ValueError, match="hold_s"):
        cc.Recipe(np.stack([P1, P2]), [1.0])
    with pytest.raises(ValueError, match="exactly one"):
        cc.RecipePlan("x", hold_s=(1.0, 1.0), fixed_psi=(None, None), incoming_nm=1.0)


@pytest.fixture(scope="module")
def truth():
    return Plant.default()


@pytest.mark.slow
@pytest.mark.parametrize("name", ["pi_paper_t2", "lqi", "mpc_daqp"])
def test_the_steady_state_shortcut_matches_the_full_simulation(truth, name):
    ctrl = make(name, design_head(truth))
    recipes = [cc.short_polish().recipe(P1), cc.short_polish().recipe(P2)]
    fast = cc.polish_doses(ctrl, truth, recipes, [5, 50])
    full = cc.polish_doses(ctrl, truth, recipes, [5, 50], shortcut=False)
    # within 0.05 kPa s of ~105 kPa s (0.05 %), where the inner loops differ by 0.2-1 %
    np.testing.assert_allclose(fast.dose_kpa_s, full.dose_kpa_s, atol=0.05)
    assert np.all(fast.unsettled == 0)
    assert np.max(np.abs(full.dose_kpa_s / full.planned_kpa_s - 1)) > 1e-3  # the effect is there to be seen


def test_a_slow_window_is_extended_until_it_settles(truth):
    ctrl = make("pi_paper_t2", design_head(truth))
    rc = [cc.long_polish().recipe(P1)]
    short = cc.polish_doses(ctrl, truth, rc, [3], window_s=0.6)  # 0.1 s after the ramp: not settled
    assert short.extended[0] >= 1 and short.unsettled[0] == 0
    never = cc.polish_doses(ctrl, truth, rc, [3], window_s=0.6, max_window_s=0.6)
    assert never.unsettled[0] == 1  # counted, and its tail mean held instead of the set pressure
    ref = cc.polish_doses(ctrl, truth, rc, [3])
    assert abs(short.dose_kpa_s - ref.dose_kpa_s).max() < 0.05 < abs(never.dose_kpa_s - ref.dose_kpa_s).max()


def test_the_ideal_inner_loop_and_determinism(truth):
    plan = cc.short_polish()
    proc = r2r.WaferProcess(film=r2r.IncomingFilm(mean_nm=600.0))
    real = proc.realise(3, 4)
    ideal = cc.run_cascade(None, r2r.KalmanGains(proc.rate_map), proc, real, plan, truth=truth)
    assert ideal.name == "ideal" and np.all(ideal.dose_error_pct == 0)
    ctrl = make("pi_paper_t2", design_head(truth))
    fac = {"pi_paper_t2": lambda: ctrl}
    a = cc.run_cascade(fac["pi_paper_t2"], r2r.KalmanGains(proc.rate_map), proc, real, plan, truth=truth, seed=9)
    b = cc.run_cascade(fac["pi_paper_t2"], r2r.KalmanGains(proc.rate_map), proc, real, plan, truth=truth, seed=9)
    np.testing.assert_array_equal(a.removal_error_pct, b.removal_error_pct)
    np.testing.assert_array_equal(a.dose_error_pct, b.dose_error_pct)
    assert not np.array_equal(a.removal_error_pct, ideal.removal_error_pct)
    # the recipes respect the pressure and wall limits the MPCs are told
    d = np.abs(np.diff(a.pressures_kpa, axis=-1))
    assert d.max() <= psi_to_kpa(0.5) + 1e-6


WAFER_DIR = Path(wafer_pkg.__file__).parent
ALLOWED = {"units", "validation", "plants", "metrics", "sim", "controllers", "analysis", "wafer"}
# and the cascade never builds a controller: factories come from its caller


@pytest.mark.parametrize("path", sorted(WAFER_DIR.glob("*.py")), ids=lambda p: p.name)
def test_layering_of_the_wafer_package(path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            mods = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            mods = [node.module or ""]
            if node.module == "mimo_cmp":  # from mimo_cmp import units, validation
                mods = [f"mimo_cmp.{a.name}" for a in node.names]
        else:
            continue
        for m in mods:
            if m.startswith("mimo_cmp."):
                assert m.split(".")[1] in ALLOWED, f"{path.name} imports {m}"
            if m.split(".")[0] == "matplotlib":
                # only inside functions
                assert node.col_offset > 0, f"{path.name} imports matplotlib at module level"


def test_importing_the_wafer_layer_loads_no_upper_layer_and_no_matplotlib():
    proc = subprocess.run([sys.executable, "-c", "import sys, mimo_cmp.wafer; print(sorted(m for m in sys.modules if "
                           "m.startswith(('matplotlib', 'mimo_cmp.studies', 'mimo_cmp.cli', 'mimo_cmp.reporting'))))"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "[]", proc.stdout + proc.stderr
