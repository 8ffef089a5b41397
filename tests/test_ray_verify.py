"""The Ray executor gives the same delta_hat and history as local execution for the same seed."""

import pytest

from hj_envs.systems import SingleIntegrator, analytic_value_function
from hj_envs.value import ShiftedValueFunction
from safety_filter import RolloutConfig, verify

ray = pytest.importorskip("ray")


@pytest.fixture(scope="module")
def ray_executor():
    from safety_filter.verification.distributed import RayExecutor

    started = not ray.is_initialized()
    ex = RayExecutor(num_cpus=2, threads_per_task=1)
    yield ex
    if started and ray.is_initialized():
        ray.shutdown()


def _counts(res):
    return [(h["level"], h["samples"], h["failures"], h["candidates"], h["state_steps"],
             h["next_delta"], h.get("test"), h.get("scenario_level"), h.get("between"))
            for h in res.history]


@pytest.mark.parametrize("method,slack", [("paper", 0.0), ("pilot", 0.01), ("pilot", 0.2)])
def test_ray_and_local_agree_exactly(ray_executor, method, slack):
    system = SingleIntegrator(mode="reach", horizon=0.5)
    vf = ShiftedValueFunction(analytic_value_function(system), -0.1)
    kw = {"rollout_config": RolloutConfig(dt=0.02), "progress": False, "shard_size": 80,
          "dt_check_samples": 0, "method": method}
    if method == "pilot":
        kw["slack"] = slack
    local = verify(vf, 0.02, 1e-3, seed=11, **kw)
    remote = verify(vf, 0.02, 1e-3, seed=11, executor=ray_executor, **kw)
    assert remote.executor == "ray" and local.executor == "local"
    assert local.method == method and local.n_samples // 80 >= 5  # really several shards
    assert remote.delta == local.delta
    assert _counts(remote) == _counts(local)
    assert remote.certified == local.certified and remote.confirm == local.confirm
    other = verify(vf, 0.02, 1e-3, seed=12, executor=ray_executor, **kw)
    assert other.delta != local.delta
