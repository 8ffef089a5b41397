"""The rocket's state constraint: exit dims, the reach-avoid VI, legacy specs, envs, rollouts."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import hj_envs  # noqa: F401  (registers the env ids)
from hj_envs.systems import make_system, system_from_spec
from hj_envs.value import AnalyticValueFunction
from safety_filter.verification.rollout import RolloutConfig, rollout
from training.losses import hjb_residual


def test_default_rocket_is_constrained_and_legacy_specs_read_as_plain():
    rocket = make_system("rocket-landing")
    assert rocket.state_constrained and rocket.exit_dims == (0, 1)
    assert rocket.params()["state_constraint"] is True
    plain = make_system("rocket-landing", state_constraint=False)
    assert not plain.state_constrained and plain.exit_dims == (0, 1, 3, 4, 5)
    assert "state_constraint" not in plain.params()  # the spec models had before the constraint
    legacy = system_from_spec(plain.spec())
    assert not legacy.state_constrained and legacy.same_as(plain)
    assert system_from_spec(rocket.spec()).same_as(rocket) and not rocket.same_as(plain)
    assert make_system("dubins3d-reach").exit_dims == (0, 1)  # theta is periodic
    with pytest.raises(ValueError, match="state_constraint"):
        make_system("rocket-landing", state_constraint=1)


def test_constraint_and_target_inside_and_outside_the_position_box():
    rocket = make_system("rocket-landing")
    x = torch.tensor([[0.0, 15.0, 0.0, 300.0, -300.0, 40.0],    # in the zone, fast: l < 0
                      [100.0, 5.0, 0.0, 0.0, 0.0, 0.0],        # under the ground beside the zone
                      [0.0, 5.0, 0.0, 0.0, 0.0, 0.0],          # under the ground below the zone
                      [160.0, 50.0, 0.0, 0.0, 0.0, 0.0]])      # past the side
    c = rocket.constraint(x)
    torch.testing.assert_close(c, torch.tensor([-5.0, 5.0, 5.0, 10.0]))
    plain_l = make_system("rocket-landing", state_constraint=False).target(x)
    torch.testing.assert_close(rocket.target(x), torch.maximum(plain_l, c))
    assert float(rocket.target(x)[0]) < 0 and (rocket.target(x)[1:] > 0).all()
    assert make_system("rocket-landing", state_constraint=False).constraint(x) is None


def test_constrained_rocket_keeps_the_lower_target_bound_only():
    rocket, plain = make_system("rocket-landing"), make_system("rocket-landing",
                                                               state_constraint=False)
    x = plain.sample_domain(256, torch.Generator().manual_seed(4))
    lo, up = rocket.target_bounds(x, 0.3, 0.01)
    plo, pup = plain.target_bounds(x, 0.3, 0.01)
    assert up is None and pup is not None
    torch.testing.assert_close(lo, plo)
    assert (lo <= rocket.target(x) + 1e-9).all()


def test_hjb_residual_adds_the_constraint_term():
    """``min(max(dV/dtau - H, V - l), V - c)``: a value below ``c`` gives a residual of at most
    ``V - c < 0`` (training pushes it up to the constraint), exactly that where the plain part is
    >= 0, and the plain residual where the constraint is slack."""
    rocket = make_system("rocket-landing")
    plain = make_system("rocket-landing", state_constraint=False)
    g = torch.Generator().manual_seed(0)
    x = rocket.sample_domain(512, g)
    grad = torch.randn(512, 6, generator=g)
    dv = torch.randn(512, generator=g)
    value = rocket.target(x) + 5.0 * torch.randn(512, generator=g)
    r = hjb_residual(rocket, x, value, grad, dv)
    base = torch.maximum(dv - rocket.hamiltonian(x, grad), value - rocket.target(x))
    torch.testing.assert_close(r, torch.minimum(base, value - rocket.constraint(x)))
    torch.testing.assert_close(hjb_residual(plain, x, value, grad, dv),
                               torch.maximum(dv - plain.hamiltonian(x, grad),
                                             value - plain.target(x)))
    below = rocket.constraint(x) - 1.0
    rb = hjb_residual(rocket, x, below, grad, dv)
    assert (rb <= -1.0 + 1e-5).all()
    waits = (dv - rocket.hamiltonian(x, grad)) >= 0
    assert waits.sum() > 100
    torch.testing.assert_close(rb[waits], torch.full((int(waits.sum()),), -1.0))
    slack = value - rocket.constraint(x) > base.abs() + 1e-3
    assert slack.sum() > 50
    torch.testing.assert_close(r[slack], base[slack])


def test_env_ends_episodes_on_position_exits_only():
    env = gym.make("hj_envs/RocketLanding-v0")
    # spinning past the sampled rate bound (10 rad/s) is not an exit any more
    env.reset(seed=0, options={"state": [0.0, 100.0, 0.0, 0.0, 0.0, 9.9]})
    _, _, terminated, _, info = env.step(np.array([1.0, 0.0], dtype=np.float32))
    assert abs(env.unwrapped.state[5]) > 10.0 and not terminated and not info["out_of_bounds"]
    # hitting the ground beside the zone is
    env.reset(seed=0, options={"state": [100.0, 10.2, 0.0, 0.0, -50.0, 0.0]})
    _, _, terminated, _, info = env.step(np.array([0.0, 0.0], dtype=np.float32))
    assert terminated and info["out_of_bounds"] and info["failure"]
    plain = gym.make("hj_envs/RocketLanding-v0", system_params={"state_constraint": False})
    plain.reset(seed=0, options={"state": [0.0, 100.0, 0.0, 0.0, 0.0, 9.9]})
    _, _, terminated, _, info = plain.step(np.array([1.0, 0.0], dtype=np.float32))
    assert terminated and info["out_of_bounds"]
    venv = gym.make_vec("hj_envs/RocketLanding-v0", num_envs=2,
                        vectorization_mode="vector_entry_point")
    high = venv.single_observation_space.high
    assert high[1] == pytest.approx(164.0) and high[5] == pytest.approx(210.0)


def test_rollouts_exit_on_the_position_box_only():
    """Spinning up past 10 rad/s on the way into the zone: the plain rocket's rollout dies at
    the rate bound (an exit of its box), the constrained one lands."""
    for constrained, fails in ((True, False), (False, True)):
        system = make_system("rocket-landing", state_constraint=constrained)
        # dV/domega = -1: the reach policy drives tau1 = +250, so omega leaves [-10, 10] at once
        vf = AnalyticValueFunction(system, lambda x, tau, s=system: s.target(x) - x[:, 5],
                                   name="spin_up")
        x0 = torch.tensor([[0.0, 20.5, 0.0, 0.0, -50.0, 9.999]])
        for full in (True, False):
            res = rollout(vf, x0, RolloutConfig(), full=full)
            assert bool(res.failed[0]) is fails
