"""Adding a system is one small file: a toy system and task defined here alone, run through the
env, the vector env and the checkers (acceptance 5 of the foundation issue)."""

import warnings

import numpy as np
import torch
from gymnasium.utils.env_checker import check_env

from hj_envs import Box, ControlAffineSystem, ReachabilityEnv, ReachabilityVectorEnv
from hj_envs.envs import Task


# ---------------------------------------------------------------- the whole definition: 40 lines
class Integrator2D(ControlAffineSystem):
    """x' = u, y' = w, |u|, |w| <= 1; avoid the unit disk around (0.5, 0)."""

    name = "toy-integrator-2d"
    state_names = ("x", "y")
    control_names = ("u", "w")

    def __init__(self, horizon: float = 1.0):
        self._setup(mode="avoid", horizon=horizon, control_set=Box([-1, -1], [1, 1]),
                    domain=((-2.0, -2.0), (2.0, 2.0)))

    def drift(self, s, ops):
        return [0.0, 0.0]

    def control_matrix(self, s, ops):
        return [[1.0, 0.0], [0.0, 1.0]]

    def target_columns(self, s, ops):
        return ops.sqrt((s[0] - 0.5) ** 2 + s[1] ** 2) - 0.3

    def params(self):
        return {"horizon": self.horizon}


class GoRight(Task):
    dt, max_episode_steps = 0.05, 80

    def sample_initial_state(self, rng):
        return np.array([-1.5, rng.uniform(-0.2, 0.2)])

    def success(self, s, ops):
        return s[0] >= 1.5

    def progress(self, s, ops):
        return s[0]
# ----------------------------------------------------------------------------------------------


def test_toy_system_through_env_and_checkers():
    system = Integrator2D()
    env = ReachabilityEnv(system=system, task=GoRight(system))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env, skip_render_check=True)  # no spec: rendering is tested via gym.make
    obs, _ = env.reset(seed=0)
    for _ in range(80):
        obs, r, term, trunc, info = env.step(np.array([1.0, 0.0], dtype=np.float32))
        if term:
            break
    # straight right from y in [-0.2, 0.2] crosses the disk around (0.5, 0): failure
    assert info["failure"] and info["cost"] == 1.0
    obs, _ = env.reset(options={"state": [-1.5, 1.0]})
    for _ in range(80):
        obs, r, term, trunc, info = env.step(np.array([1.0, 0.0], dtype=np.float32))
        if term:
            break
    assert info["success"]
    # Hamiltonian derived from the box: max over u of <p, u> = |p1| + |p2|
    p = torch.tensor([[0.3, -2.0]], dtype=torch.float64)
    x = torch.zeros(1, 2, dtype=torch.float64)
    assert torch.isclose(system.hamiltonian(x, p), torch.tensor([2.3], dtype=torch.float64))
    venv = ReachabilityVectorEnv(4, system=system, task=GoRight(system))
    vobs, _ = venv.reset(seed=0)
    assert vobs.shape == (4, 2)


class DisturbedIntegrator(ControlAffineSystem):
    """x' = u + d with |u| <= 1, |d| <= 0.4: the disturbance opposes the control."""

    name = "toy-disturbed"
    state_names = ("x",)
    control_names = ("u",)

    def __init__(self, mode="avoid"):
        self._setup(mode=mode, horizon=1.0, control_set=Box([-1], [1]), domain=((-1,), (1,)),
                    disturbance_set=Box([-0.4], [0.4]))

    def drift(self, s, ops):
        return [0.0]

    def control_matrix(self, s, ops):
        return [[1.0]]

    def disturbance_matrix(self, s, ops):
        return [[1.0]]

    def target_columns(self, s, ops):
        return s[0]

    def params(self):
        return {"mode": self.mode}


def test_disturbance_opposes_control():
    p = torch.tensor([[2.0], [-1.0]], dtype=torch.float64)
    x = torch.zeros(2, 1, dtype=torch.float64)
    avoid = DisturbedIntegrator("avoid")
    # max_u min_d p (u + d) = |p| (1 - 0.4)
    torch.testing.assert_close(avoid.hamiltonian(x, p), torch.tensor([1.2, 0.6], dtype=torch.float64))
    torch.testing.assert_close(avoid.optimal_disturbance(x, p),
                               torch.tensor([[-0.4], [0.4]], dtype=torch.float64))
    reach = DisturbedIntegrator("reach")
    # min_u max_d p (u + d) = -|p| (1 - 0.4)
    torch.testing.assert_close(reach.hamiltonian(x, p), torch.tensor([-1.2, -0.6], dtype=torch.float64))
