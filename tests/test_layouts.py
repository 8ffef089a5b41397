"""Randomised layouts: parameter dimensions in the system contract, the slice of one layout, the
layout env, conditional (one-layout) certificates and per-layout ground truth."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import hj_envs  # noqa: F401  (registers the env ids)
from hj_envs import make_system
from hj_envs.slices import ParameterSlice, SlicedValueFunction, lift, random_layouts
from hj_envs.system import ControlAffineSystem
from hj_envs.value import AnalyticValueFunction

ENV_ID = "hj_envs/Dubins3DAvoidRandomLayout-v0"
LAYOUT = {"ox": 0.1, "oy": -0.05, "radius": 0.22}


@pytest.fixture(scope="module")
def system():
    return make_system("dubins3d-layout")


def test_parameter_dimensions_have_zero_dynamics_and_never_exit(system):
    x = system.sample_domain(256, torch.Generator().manual_seed(0))
    u = torch.rand(256, 1) * 2.2 - 1.1
    dx = system.dynamics(x, u)
    assert torch.all(dx[:, 3:] == 0)
    assert torch.allclose(dx[:, 0], 0.6 * torch.cos(x[:, 2]))
    assert torch.allclose(dx[:, 2], u[:, 0])
    assert system.param_dims == (3, 4, 5) and system.param_names == ("ox", "oy", "radius")
    assert system.exit_dims == (0, 1)  # the car's plane only; the layout never leaves its box


def test_target_is_the_layouts_disk_and_its_gradient_the_autograd_one(system):
    x = system.sample_domain(512, torch.Generator().manual_seed(1))
    l, g = system.target_and_gradient(x)
    want = torch.hypot(x[:, 0] - x[:, 3], x[:, 1] - x[:, 4]) - x[:, 5]
    assert torch.allclose(l, want, atol=1e-6)
    _, g_auto = ControlAffineSystem.target_and_gradient(system, x)
    assert torch.allclose(g, g_auto, atol=1e-5)


def test_layout_box_keeps_every_disk_inside_and_the_goal_outside(system):
    with pytest.raises(ValueError, match="inside the domain"):
        make_system("dubins3d-layout", radius_range=(0.15, 0.8))
    with pytest.raises(ValueError, match="radius"):
        make_system("dubins3d-layout", radius_range=(0.3, 0.2))
    # the task's goal (0.8, 0) lies outside every disk of the box
    gx = 0.8 - system.domain_high[3]
    assert gx > system.domain_high[5]


def test_slice_rows_are_the_base_rows_at_the_fixed_values(system):
    sl = ParameterSlice(system, LAYOUT)
    assert sl.state_names == ("px", "py", "theta") and sl.periodic_dims == (2,)
    assert sl.exit_dims == (0, 1) and sl.param_dims == ()
    xs = sl.sample_domain(128, torch.Generator().manual_seed(2))
    full = lift(sl, xs)
    assert torch.all(full[:, 3] == 0.1) and torch.all(full[:, 5] == 0.22)
    u = torch.rand(128, 1)
    assert torch.allclose(sl.dynamics(xs, u), system.dynamics(full, u)[:, :3])
    assert torch.allclose(sl.target(xs), system.target(full))
    lo, up = sl.target_bounds(xs, 0.5, 0.05)
    lo_b, up_b = system.target_bounds(full, 0.5, 0.05)
    assert torch.equal(lo, lo_b) and torch.equal(up, up_b)
    from hj_envs.systems import system_from_spec

    assert system_from_spec(sl.spec()).same_as(sl)


def test_slice_refuses_moving_states_unknown_names_and_values_outside_the_box(system):
    with pytest.raises(ValueError, match="not parameter dimensions"):
        ParameterSlice(system, {"px": 0.0})
    with pytest.raises(ValueError, match="no such state"):
        ParameterSlice(system, {"oz": 0.0})
    with pytest.raises(ValueError, match="outside its domain"):
        ParameterSlice(system, {"radius": 0.5})
    with pytest.raises(ValueError, match="finite"):
        ParameterSlice(system, {"ox": float("nan")})


def test_sliced_value_is_the_base_value_at_the_lifted_state(system):
    def fn(x, tau):
        return system.target(x) - 0.3 * tau + 0.1 * torch.sin(x[:, 2]) * x[:, 5]

    base = AnalyticValueFunction(system, fn, "layout-test")
    sv = SlicedValueFunction(base, LAYOUT)
    xs = sv.system.sample_domain(64, torch.Generator().manual_seed(3))
    v, g = sv.value_and_gradient(xs, 0.7)
    vb, gb = base.value_and_gradient(lift(sv.system, xs), 0.7)
    assert torch.allclose(v, vb) and torch.allclose(g, gb[:, :3])
    assert sv.fingerprint()["fixed"] == LAYOUT


def test_random_layouts_are_seeded_and_inside_the_box(system):
    a, b = random_layouts(system, 8, 5), random_layouts(system, 8, 5)
    assert a == b and a != random_layouts(system, 8, 6)
    for lay in a:
        for i, name in zip(system.param_dims, system.param_names):
            assert system.domain_low[i] <= lay[name] <= system.domain_high[i]
    with pytest.raises(ValueError):
        random_layouts(make_system("dubins3d-avoid"), 2)


def test_env_draws_a_layout_per_episode_and_options_fix_it():
    env = gym.make(ENV_ID)
    layouts = set()
    for seed in range(6):
        obs, info = env.reset(seed=seed)
        assert obs.shape == (6,) and not info["failure"]
        layouts.add(tuple(np.round(obs[3:], 6)))
        assert info["target"] == pytest.approx(
            math.hypot(obs[0] - obs[3], obs[1] - obs[4]) - obs[5], abs=1e-5)
    assert len(layouts) == 6
    obs, _ = env.reset(seed=0, options={"layout": LAYOUT})
    assert np.allclose(obs[3:], [0.1, -0.05, 0.22])
    obs, _ = env.reset(seed=0, options={"layout": {"radius": 0.3}})  # the rest drawn
    assert obs[5] == pytest.approx(0.3)
    for bad, match in (({"x": 1.0}, "not among"), ({"radius": 0.9}, "outside"),
                       ([0.1, 0.0, 0.2], "dict")):
        with pytest.raises(ValueError, match=match):
            env.reset(options={"layout": bad})
    with pytest.raises(ValueError, match="not both"):
        env.reset(options={"layout": LAYOUT, "state": obs})
    # the obstacle never moves, and hitting it is the failure
    env.reset(seed=1, options={"layout": {"ox": 0.0, "oy": 0.0, "radius": 0.3}})
    env.unwrapped._s[1] = 0.0
    env.unwrapped._s[2] = 0.0
    done, info = False, {}
    while not done:
        obs, _, term, trunc, info = env.step(np.zeros(1, dtype=np.float32))
        assert np.allclose(obs[3:], [0.0, 0.0, 0.3])
        done = term or trunc
    assert info["failure"] and obs[0] == pytest.approx(-0.3, abs=0.6 * 0.05 + 1e-6)


def test_observation_bounds_of_the_layout_are_its_box(system):
    env = gym.make(ENV_ID)
    space = env.observation_space
    for i in system.param_dims:
        assert space.low[i] == np.float32(system.domain_low[i])
        assert space.high[i] == np.float32(system.domain_high[i])
    for _ in range(20):
        assert space.contains(env.reset()[0])


def test_other_systems_have_no_layout_to_fix():
    env = gym.make("hj_envs/Dubins3DAvoid-v0")
    with pytest.raises(ValueError, match="no parameter dimensions"):
        env.reset(options={"layout": {"ox": 0.0}})


def test_vector_env_layout_option_sets_every_row():
    venv = gym.make_vec(ENV_ID, num_envs=5, vectorization_mode="vector_entry_point")
    obs, _ = venv.reset(seed=3)
    assert len({tuple(o[3:]) for o in obs}) == 5
    obs, _ = venv.reset(seed=3, options={"layout": LAYOUT})
    assert np.allclose(obs[:, 3:], [0.1, -0.05, 0.22])


def test_render_draws_this_episodes_obstacle():
    env = gym.make(ENV_ID, render_mode="rgb_array")
    frames = []
    for lay in ({"ox": -0.1, "oy": -0.2, "radius": 0.15}, {"ox": 0.3, "oy": 0.2, "radius": 0.15}):
        env.reset(seed=0, options={"layout": lay})
        frames.append(env.render().astype(int))
    # the two frames differ where the disks are, and each disk's centre is drawn reddish
    assert np.abs(frames[0] - frames[1]).sum() > 0
    h, w = frames[0].shape[:2]
    for img, (ox, oy) in zip(frames, ((-0.1, -0.2), (0.3, 0.2))):
        fx, fy = (ox + 1) / 2, (oy + 1) / 2
        found = False  # search a small window around the disk centre (axes margins)
        for dx in range(-40, 41, 4):
            for dy in range(-40, 41, 4):
                r, g, b = img[int((1 - fy) * h) + dy, int(fx * w) + dx]
                found |= r > g + 40 and r > b + 40
        assert found


def test_one_layout_certificate_is_for_the_slice(system):
    from safety_filter.verification.verify import verify

    def fn(x, tau):  # a conservative value: the disk grown by the distance a car covers
        return system.target(x) - 0.6 * tau

    vf = AnalyticValueFunction(system, fn, "layout-rate-bound")
    res = verify(vf, 0.1, 1e-2, seed=0, fixed=LAYOUT, progress=False, dt_check_samples=0,
                 threads=1)
    assert res.certified
    assert res.system_spec["name"] == "dubins3d-layout/slice"
    assert res.system_spec["params"]["fixed"] == LAYOUT
    assert res.value_fingerprint["fixed"] == LAYOUT
    assert "ox = 0.1, oy = -0.05, radius = 0.22 fixed" in res.guarantee
    # the joint certificate of the same value function binds to the whole system
    joint = verify(vf, 0.1, 1e-2, seed=0, progress=False, dt_check_samples=0, threads=1)
    assert joint.system_spec["name"] == "dubins3d-layout" and "fixed" not in \
        joint.value_fingerprint
    assert "joint domain of states and parameters (ox, oy, radius)" in joint.guarantee


def test_cli_fix_arguments():
    from hjr.errors import CLIError
    from hjr.loading import parse_fixed

    assert parse_fixed(["ox=0.2", "radius=0.3"]) == {"ox": 0.2, "radius": 0.3}
    for bad in (["ox"], ["ox=abc"], ["=1"]):
        with pytest.raises(CLIError):
            parse_fixed(bad)


def test_layout_scores_of_a_layouts_own_grid_are_exact(system, tmp_path):
    pytest.importorskip("hj_reachability")
    from training.evaluate import ground_truth, layout_scores

    sl = ParameterSlice(system, LAYOUT)
    grid = ground_truth(sl, 31, tmp_path)

    def fn(x, tau):  # the layout's grid read through the whole system's states
        return grid.value(x[:, :3].contiguous(), tau)

    learned = AnalyticValueFunction(system, fn, "layout-grid")
    out = layout_scores(learned, [LAYOUT], 31, 20_000, delta=0.0, cache_dir=tmp_path)
    row = out["layouts"][0]
    assert row["iou"] == 1.0 and row["false_safe"] == 0.0
    assert row["recovered_false_safe_of_set"] == 0.0
    # the grid agrees with the fixed-obstacle car's grid moved to the layout's centre (the value
    # is translation-invariant); compared away from the domain's edges
    from hj_envs.ground_truth import solve

    car = solve(make_system("dubins3d-avoid", radius=0.22), grid_points=31, times=3)
    xs = sl.sample_domain(20_000, torch.Generator().manual_seed(4))
    xs = xs[((xs[:, 0] - 0.1).abs() < 0.8) & ((xs[:, 1] + 0.05).abs() < 0.8)]
    moved = xs.clone()
    moved[:, 0] -= 0.1
    moved[:, 1] += 0.05
    agree = ((grid.value(xs, 1.0) > 0) == (car.value(moved, 1.0) > 0)).float().mean()
    assert agree > 0.99


def test_shipped_layout_model_matches_each_layouts_grid():
    """The shipped network against two layouts' own (coarse) grids: the per-layout BRT is learned,
    not one averaged obstacle (a network that ignored the parameters would miss the moved and
    resized disks)."""
    pytest.importorskip("hj_reachability")
    from training import load_pretrained
    from training.evaluate import layout_scores

    vf = load_pretrained("dubins3d-layout")
    lays = [{"ox": -0.1, "oy": 0.2, "radius": 0.15}, {"ox": 0.3, "oy": -0.2, "radius": 0.3}]
    out = layout_scores(vf, lays, 31, 20_000, cache_dir=None)
    for row in out["layouts"]:
        assert row["iou"] >= 0.93, row  # the 101^3 figures are in benchmarks/results
        assert row["false_safe"] <= 0.01, row


def test_cli_ground_truth_and_plot_of_one_layout(tmp_path, capsys):
    pytest.importorskip("hj_reachability")
    from hj_envs.ground_truth import load_ground_truth
    from hjr.main import main

    fix = ["--fix", "ox=0.1", "--fix", "oy=-0.05", "--fix", "radius=0.22"]
    out = tmp_path / "lay.npz"
    assert main(["ground-truth", "dubins3d-layout", *fix, "--grid", "21", "--times", "3",
                 "--out", str(out)]) == 0
    gt = load_ground_truth(out)  # rebuilt from the stored slice spec
    assert gt.system.name == "dubins3d-layout/slice" and gt.system.fixed == LAYOUT
    png = tmp_path / "lay.png"
    assert main(["plot", "slices", "--learned", "dubins3d-layout", *fix, "--truth", str(out),
                 "--resolution", "21", "--out", str(png)]) == 0
    assert png.stat().st_size > 1000
    capsys.readouterr()
    assert main(["plot", "slices", "--learned", "dubins3d-layout", "--fix", "px=0.1",
                 "--out", str(png)]) == 2
    assert "not parameter dimensions" in capsys.readouterr().err
