"""Analytic check (issue 3, item 1) at a CI budget: the exact form on the 2-D single integrator."""

from __future__ import annotations

import hj_envs
from hj_envs.systems import analytic_value_function
from training import preset, train
from training.evaluate import analytic_error


def test_single_integrator_exact_small_budget(tmp_path):
    """~15 s: 500 steps of the cpu preset's network. The full preset (3000 steps) reaches
    mean 0.0066 / max 0.039 here; this budget gets mean 0.0148 / max 0.134 (800 steps, the
    budget before: 0.0143 / 0.131; 600: 0.0161 / 0.162; 400: 0.0203 / 0.214, which fails)."""
    system = hj_envs.make_system("single-integrator")
    cfg = preset("single-integrator", "cpu", steps=500, curriculum_steps=250, points=2000,
                 kink_points=250, progress=False, threads=1)
    result = train(system, cfg, tmp_path / "si")
    err = analytic_error(result.value_function, analytic_value_function(system), n=10000, seed=7)
    assert err["mean"] <= 0.03, err
    assert err["max"] <= 0.2, err
