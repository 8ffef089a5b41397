"""Verification-guided refinement (training.retraining + safety_filter.verification.round_evaluation).

The 2-D single integrator's avoid value is known in closed form (``V = ||x|| - R``: moving straight
away is optimal, so the true safe set is everything outside the disk, ``1 - pi R^2 / 4`` of the
domain). A random network with a large output scale induces a policy that walks into the disk from
much of the domain, so its certified set starts small; refinement must grow it to the closed form.
"""

from __future__ import annotations

import math

import pytest
import torch

from hj_envs.systems.single_integrator import SingleIntegrator
from safety_filter.verification.rollout import RolloutConfig, rollout
from safety_filter.verification.round_evaluation import scenario_evaluator, trajectory_costs
from training import random_value_function
from training.losses import rollout_bound_loss
from training.retraining import RefineConfig, RoundEvaluation, refine

ROLL = RolloutConfig(dt=0.02)


def _setup():
    system = SingleIntegrator(dim=2, mode="avoid")
    vf = random_value_function(system, width=32, depth=2, seed=0, omega_0=10.0, output_scale=3.0)
    evaluate = scenario_evaluator(epsilon=0.02, beta=1e-3, probes=1500, volume_samples=40000,
                                  rollout_config=ROLL, shard_size=1024)
    config = RefineConfig(rounds=3, steps_per_round=120, points=800, focus_points=200,
                          band_points=200, supervision_points=400, lr=1e-3, patience=3,
                          threads=1, progress=False)
    return system, vf, evaluate, config


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    _, vf, evaluate, config = _setup()
    return refine(vf, evaluate, tmp_path_factory.mktemp("refine") / "run", config)


def test_refinement_grows_the_certified_set_to_the_closed_form(uninterrupted):
    res = uninterrupted
    vols = [h["certified_volume"] for h in res.history]
    closed_form = 1 - math.pi * 0.25 ** 2 / 4
    assert vols[0] < 0.5, vols  # the random network's policy fails from much of the domain
    assert res.best_certified_volume == max(vols)
    assert abs(res.best_certified_volume - closed_form) < 0.01, (vols, closed_form)
    # the certified set of the best model lies (up to eps) outside the true unsafe disk
    system = res.value_function.system
    x = system.sample_domain(50000, torch.Generator().manual_seed(5))
    with torch.no_grad():
        v = res.value_function.value(x, torch.full((x.shape[0],), 1.0))
    delta = res.history[res.best_round]["delta"]
    certified = v > delta
    unsafe = x.norm(dim=-1) <= 0.25
    assert (certified & unsafe).sum() / certified.sum() <= 0.02


def test_refinement_keeps_the_best_model_never_a_worse_one(uninterrupted):
    res = uninterrupted
    best = res.history[res.best_round]
    assert all(h["certified_volume"] <= best["certified_volume"] for h in res.history)
    from training.io import load_value_function

    saved = load_value_function(res.model_path)
    assert saved.fingerprint() == res.value_function.fingerprint()
    assert saved.metadata["refine"]["round"] == res.best_round


def test_refinement_resumes_to_the_same_result(tmp_path, uninterrupted):
    _, vf, evaluate, config = _setup()
    first = refine(vf, evaluate, tmp_path / "run", config, max_rounds=1)
    assert first.stopped.startswith("paused")
    with pytest.raises(ValueError, match="already holds a refinement run"):
        refine(vf, evaluate, tmp_path / "run", config)
    _, vf2, _, _ = _setup()  # a fresh process would start from the input model again
    second = refine(vf2, evaluate, tmp_path / "run", config, resume=True)
    assert second.value_function.fingerprint() == uninterrupted.value_function.fingerprint()
    strip = [{k: v for k, v in h.items() if not k.endswith("_s")} for h in second.history]
    want = [{k: v for k, v in h.items() if not k.endswith("_s")} for h in uninterrupted.history]
    assert strip == want
    with pytest.raises(ValueError, match="different refinement config"):
        refine(vf2, evaluate, tmp_path / "run", RefineConfig(lr=1.0), resume=True)


def test_rollout_bound_loss_is_one_sided():
    v = torch.tensor([1.0, -1.0, 0.5, -0.5])
    # avoid: success (J > 0) needs V >= J; failure (J <= 0) needs V <= J
    j = torch.tensor([2.0, -2.0, 0.25, -0.75])
    r = rollout_bound_loss("avoid", v, j)  # penalties 1, 1, 0, 0.25
    assert r.item() == pytest.approx((1 + 1 + 0 + 0.25) / 4)
    # reach: success (J <= 0) needs V <= J; failure (J > 0) needs V >= J
    r = rollout_bound_loss("reach", v, j)  # penalties 1, 1, 0, 0.25
    assert r.item() == pytest.approx((1 + 1 + 0.25 + 0) / 4)
    with pytest.raises(ValueError, match="mode"):
        rollout_bound_loss("other", v, j)
    with pytest.raises(ValueError, match="shapes"):
        rollout_bound_loss("avoid", v, j[:2])


def test_trajectory_costs_agree_with_rollout():
    system = SingleIntegrator(dim=2, mode="avoid")
    vf = random_value_function(system, width=32, depth=2, seed=0, omega_0=10.0, output_scale=3.0)
    x0 = system.sample_domain(300, torch.Generator().manual_seed(2))
    tc = trajectory_costs(vf, x0, ROLL, record_every=10, batch_size=128)
    ref = rollout(vf, x0, ROLL, full=True)
    assert torch.equal(tc.failed, ref.failed)
    assert torch.allclose(tc.J0, ref.cost)
    K = ROLL.steps(1.0)
    rows = math.ceil(K / 10)
    assert tc.x.shape == (rows * 300, 2) and tc.cost.shape == (rows * 300,)
    assert torch.equal(tc.x[:300], x0) and torch.allclose(tc.cost[:300], ref.cost)
    # cost-to-go from later states is a min over fewer steps: never below the start's
    later = tc.cost.reshape(rows, 300)
    assert (later >= later[0] - 1e-6).all()
    assert torch.allclose(tc.tau.reshape(rows, 300)[:, 0],
                          torch.tensor([1.0 - k * 0.02 for k in range(0, K, 10)]))


def test_refine_rejects_bad_evaluations_and_configs(tmp_path):
    system = SingleIntegrator(dim=2, mode="avoid")
    vf = random_value_function(system, width=16, depth=1, seed=0)

    def bad(vf, r):
        z = torch.zeros(0, 3)
        return RoundEvaluation(0.0, True, 0.5, 0.5, z, z, z, torch.zeros(0), torch.zeros(0))

    with pytest.raises(ValueError, match="failing_states must have shape"):
        refine(vf, bad, tmp_path / "a", RefineConfig(progress=False, threads=1))
    with pytest.raises(ValueError, match="steps_per_round"):
        RefineConfig(steps_per_round=-1)
    with pytest.raises(ValueError, match="lr"):
        RefineConfig(lr=float("nan"))
    with pytest.raises(ValueError, match="failure_weight"):
        RefineConfig(failure_weight=-1.0)
    with pytest.raises(TypeError, match="NeuralValueFunction"):
        refine(object(), bad, tmp_path / "b")


def test_hjr_refine_pauses_resumes_and_certifies(tmp_path, capsys):
    from hjr.main import main
    from safety_filter.trust.certificate import read_certificate
    from training.io import load_value_function, save_value_function

    system = SingleIntegrator(dim=2, mode="avoid")
    vf = random_value_function(system, width=16, depth=1, seed=1, omega_0=10.0, output_scale=3.0)
    save_value_function(vf, tmp_path / "start")
    args = ["refine", str(tmp_path / "start"), "--out", str(tmp_path / "run"), "--rounds", "2",
            "--steps-per-round", "30", "--points", "300", "--focus-points", "50",
            "--band-points", "50", "--supervision-points", "100", "--lr", "1e-3", "--probes",
            "300", "--round-epsilon", "0.05", "--round-beta", "0.01", "--epsilon", "0.05",
            "--beta", "0.01", "--dt", "0.02", "--threads", "1", "--no-progress"]
    assert main(args + ["--max-rounds", "1"]) == 0
    assert "paused" in capsys.readouterr().err
    assert not (tmp_path / "run" / "certificate.json").exists()
    code = main(args + ["--resume"])
    out = capsys.readouterr().out
    assert "round  learned  certified" in out and "certificate of" in out
    final = load_value_function(tmp_path / "run" / "final")
    cert = read_certificate(tmp_path / "run" / "certificate.json", final)  # bound to that model
    assert code == (0 if cert["converged"] else 1)
    info = cert["extra"]["refinement"]
    vols = info["certified_volumes"]
    assert info["rounds"] == 3 and str(info["certified_round"]) in vols
    assert "0" in vols and str(info["best_round"]) in vols  # the input and the loop's best
    assert vols[str(info["certified_round"])] == max(vols.values())  # never worse than the input


def _tiny(tmp_path):
    system = SingleIntegrator(dim=2, mode="avoid")
    vf = random_value_function(system, width=16, depth=1, seed=2, omega_0=10.0, output_scale=0.3)
    cfg = RefineConfig(rounds=2, steps_per_round=10, points=200, focus_points=50, band_points=50,
                       supervision_points=100, threads=1, progress=False)
    return vf, cfg


def test_band_probes_lie_just_inside_the_verified_level(tmp_path):
    vf, _ = _tiny(tmp_path)
    n = 600
    evaluate = scenario_evaluator(epsilon=0.05, beta=0.01, probes=n, volume_samples=20000,
                                  rollout_config=ROLL, shard_size=512, band_probe_share=0.5,
                                  band_probe_volume=0.05)
    ev = evaluate(vf, 0)
    assert ev.certified
    starts = ev.supervision_x[:n]  # the start rows come first, in probe order: band last
    with torch.no_grad():
        v = vf.value(starts, torch.full((n,), 1.0))
    band = v[-n // 2:]
    assert (band > ev.delta).all()
    x = vf.system.sample_domain(20000, torch.Generator().manual_seed(9))
    with torch.no_grad():
        vv = vf.value(x, torch.full((x.shape[0],), 1.0))
    inside = vv[vv > ev.delta]
    # the band holds 5% of the certified set: its values stay below the certified set's 10% point
    assert band.max() <= torch.quantile(inside, 0.10)


def test_a_run_written_before_the_newer_fields_resumes(tmp_path):
    import json

    vf, cfg = _tiny(tmp_path)
    evaluate = scenario_evaluator(epsilon=0.05, beta=0.01, probes=200, volume_samples=5000,
                                  rollout_config=ROLL, shard_size=512)
    refine(vf, evaluate, tmp_path / "run", cfg, max_rounds=1)
    state_path = tmp_path / "run" / "refine_state.json"
    st = json.loads(state_path.read_text())
    for k in ("boundary_weight", "failure_weight", "keep_rounds", "failure_pool", "anchor_weight",
              "pde_weight"):
        st["config"].pop(k)
    state_path.write_text(json.dumps(st))
    res = refine(vf, evaluate, tmp_path / "run", cfg, resume=True)
    assert [h["round"] for h in res.history] == [0, 1, 2]
    with pytest.raises(ValueError, match="failure_weight"):
        refine(vf, evaluate, tmp_path / "run", RefineConfig(**{**cfg.to_dict(),
                                                              "failure_weight": 1.0}),
               resume=True)


def _synthetic(fail_rounds: tuple[int, ...]):
    """An evaluator that reports failed rollouts from ``(0.5, 0.5)`` in ``fail_rounds`` only
    (cost -1 at tau = T) and sound rows elsewhere with cost 0.2, whatever the model."""
    def evaluate(vf, r):
        g = torch.Generator().manual_seed(100 + r)
        sound = vf.system.sample_domain(64, g) * 0.3 - 0.5
        rows = [sound]
        costs = [torch.full((64,), 0.2)]
        if r in fail_rounds:
            rows.append(torch.tensor([[0.5, 0.5]]).repeat(16, 1))
            costs.append(torch.full((16,), -1.0))
        x = torch.cat(rows)
        fails = x[64:]
        return RoundEvaluation(0.0, True, 0.5, 0.5, fails, torch.zeros(0, 2), x,
                               torch.full((x.shape[0],), 1.0), torch.cat(costs))
    return evaluate


def _value_at(vf, x):
    with torch.no_grad():
        return vf.value(x, torch.full((x.shape[0],), 1.0))


def test_failure_pool_keeps_a_failure_seen_once(tmp_path):
    from training.io import load_value_function

    x_f = torch.tensor([[0.5, 0.5]])
    out = {}
    for cap in (0, 100):
        vf, _ = _tiny(tmp_path)
        cfg = RefineConfig(rounds=3, steps_per_round=40, points=200, focus_points=0,
                           band_points=0, supervision_points=64, failure_weight=1.0,
                           failure_pool=cap, lr=2e-3, patience=5, threads=1, progress=False)
        start = float(_value_at(vf, x_f))
        refine(vf, _synthetic((0,)), tmp_path / f"run{cap}", cfg)
        cur = load_value_function(tmp_path / f"run{cap}" / "current")
        out[cap] = float(_value_at(cur, x_f))
    assert start > -1.0  # the failed row asks for V <= -1 there
    # with the pool, rounds 1 and 2 still train on round 0's failure; without it only round 0 does
    assert out[100] < out[0]
    import safetensors.torch
    kept = safetensors.torch.load_file(str(tmp_path / "run100" / "failure_pool.safetensors"))
    assert kept["x"].shape == (16, 2) and torch.equal(kept["x"], x_f.repeat(16, 1))
    assert (kept["cost"] == -1.0).all()
    assert not (tmp_path / "run0" / "failure_pool.safetensors").exists()


def test_anchor_keeps_the_round_close_to_its_start(tmp_path):
    x = SingleIntegrator(dim=2, mode="avoid").sample_domain(4000, torch.Generator().manual_seed(5))
    moved = {}
    for w in (0.0, 20.0):
        vf, _ = _tiny(tmp_path)
        v0 = _value_at(vf, x)
        cfg = RefineConfig(rounds=1, steps_per_round=60, points=300, focus_points=50,
                           band_points=0, supervision_points=64, failure_weight=1.0,
                           anchor_weight=w, lr=2e-3, patience=5, threads=1, progress=False)
        refine(vf, _synthetic((0, 1)), tmp_path / f"a{w}", cfg, max_rounds=1)
        from training.io import load_value_function
        cur = load_value_function(tmp_path / f"a{w}" / "current")
        moved[w] = float((_value_at(cur, x) - v0).abs().mean())
    assert moved[0.0] > 0.01  # the round does move the model
    assert moved[20.0] < 0.5 * moved[0.0]


def test_terminal_loss_is_kept_when_the_supervision_is_on(tmp_path):
    """The vanilla form's ``|V(x, 0) - l(x)|`` term stays in the loss beside the rollout term."""
    from training.io import load_value_function

    system = SingleIntegrator(dim=2, mode="avoid")
    x = system.sample_domain(2000, torch.Generator().manual_seed(6))
    err = {}
    for w in (0.0, 5.0):
        vf = random_value_function(system, width=16, depth=1, seed=2, parameterization="vanilla",
                                   omega_0=10.0, output_scale=0.3)
        cfg = RefineConfig(rounds=1, steps_per_round=80, points=300, focus_points=0,
                           band_points=0, supervision_points=64, boundary_weight=w, lr=2e-3,
                           patience=5, threads=1, progress=False)
        refine(vf, _synthetic((0,)), tmp_path / f"t{w}", cfg, max_rounds=1)
        cur = load_value_function(tmp_path / f"t{w}" / "current")
        with torch.no_grad():
            v0 = cur.value(x, torch.zeros(x.shape[0]))
        err[w] = float((v0 - system.target(x)).abs().mean())
    assert err[5.0] < 0.7 * err[0.0]


def test_without_the_residual_a_round_moves_v_only_where_the_rows_ask(tmp_path):
    from training.io import load_value_function

    x_f = torch.tensor([[0.5, 0.5]])
    x = SingleIntegrator(dim=2, mode="avoid").sample_domain(4000, torch.Generator().manual_seed(8))
    vf, _ = _tiny(tmp_path)
    v0, vf0 = _value_at(vf, x), float(_value_at(vf, x_f))
    cfg = RefineConfig(rounds=1, steps_per_round=80, points=300, focus_points=0, band_points=0,
                       supervision_points=64, supervision_weight=0.0, failure_weight=1.0,
                       anchor_weight=5.0, pde_weight=0.0, lr=2e-3, patience=5, threads=1,
                       progress=False)
    refine(vf, _synthetic((0,)), tmp_path / "ft", cfg, max_rounds=1)
    cur = load_value_function(tmp_path / "ft" / "current")
    drop = vf0 - float(_value_at(cur, x_f))
    assert drop > 0.3  # pulled towards the failed rows' cost, -1
    assert float((_value_at(cur, x) - v0).abs().mean()) < 0.2 * drop
    with pytest.raises(ValueError, match="pde_weight 0"):
        RefineConfig(pde_weight=0.0, supervision_weight=0.0)


def test_probe_level_draws_the_learned_half_above_it(tmp_path):
    vf, _ = _tiny(tmp_path)
    n, level = 600, 0.1
    evaluate = scenario_evaluator(epsilon=0.05, beta=0.01, probes=n, volume_samples=5000,
                                  rollout_config=ROLL, shard_size=512, probe_level=level)
    ev = evaluate(vf, 0)
    starts = ev.supervision_x[:n]  # domain half first, then the learned half
    v = _value_at(vf, starts)
    assert (v[n // 2:] > level).all()
    assert (v[: n // 2] <= level).any()  # the domain half is not restricted


def test_failure_ceiling_stops_the_pull_at_the_ceiling(tmp_path):
    """A failed row (cost -1) pulls V down to -1 without a ceiling; with ``failure_ceiling = c``
    above -1 the pull stops at c: V ends near c, far above where the plain pull takes it."""
    from training.io import load_value_function
    from training.losses import failure_ceiling_loss

    v = torch.tensor([0.5, 0.1, -0.5])
    j = torch.tensor([-1.0, -1.0, -1.0])
    assert float(failure_ceiling_loss(v, j, 0.2)) == pytest.approx(0.3 / 3)  # relu(V - 0.2)
    assert float(failure_ceiling_loss(v, j, -2.0)) == pytest.approx(float(
        rollout_bound_loss("avoid", v, j)))  # below J: the plain pull to J

    x_f = torch.tensor([[0.5, 0.5]])
    end = {}
    for c in (None, "set"):
        vf, _ = _tiny(tmp_path)
        start = float(_value_at(vf, x_f))
        ceiling = None if c is None else start - 0.3
        cfg = RefineConfig(rounds=1, steps_per_round=150, points=300, focus_points=0,
                           band_points=0, supervision_points=64, supervision_weight=0.0,
                           failure_weight=1.0, failure_ceiling=ceiling, anchor_weight=5.0,
                           pde_weight=0.0, lr=2e-3, patience=5, threads=1, progress=False)
        refine(vf, _synthetic((0,)), tmp_path / f"c{c}", cfg, max_rounds=1)
        end[c] = float(_value_at(load_value_function(tmp_path / f"c{c}" / "current"), x_f))
    assert end[None] < start - 0.6  # the plain pull goes well past the ceiling
    assert start - 0.3 - 0.08 < end["set"] < start - 0.2  # stopped at the ceiling
    with pytest.raises(ValueError, match="failure_weight a number"):
        RefineConfig(failure_ceiling=0.0)
    with pytest.raises(ValueError, match="failure_ceiling"):
        RefineConfig(failure_weight=1.0, failure_ceiling=float("nan"))
    reach = random_value_function(SingleIntegrator(dim=2, mode="reach"), width=8, depth=1, seed=0)
    with pytest.raises(ValueError, match="avoid systems"):
        refine(reach, _synthetic((0,)), tmp_path / "reach",
               RefineConfig(failure_weight=1.0, failure_ceiling=0.0, progress=False))
