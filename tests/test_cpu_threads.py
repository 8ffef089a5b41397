"""Thread choice of the Python entry points (issue 19, item 3) and MKL's fixed thread count
(item 1): ``use_threads`` restores the caller's count, ``threads=None`` chooses as the CLI does
(auto) unless the process or an enclosing call already chose, and a process that went through
``set_threads`` runs MKL without dynamic threads."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

import hj_envs.cpu as cpu
from hj_envs.systems import SingleIntegrator, analytic_value_function
from safety_filter.verification.executors import local_executor
from safety_filter.verification.rollout import RolloutConfig
from safety_filter.verification.validate import validate
from safety_filter.verification.verify import verify


@pytest.fixture
def fresh(monkeypatch):
    """A process that has not chosen threads yet (the conftest chose 1), auto returning 2 (no
    measurement), and torch's count put back afterwards."""
    before = torch.get_num_threads()
    monkeypatch.setattr(cpu, "_chosen", False)
    monkeypatch.setattr(cpu, "auto_threads", lambda window_s=0.2: 2)
    yield
    torch.set_num_threads(before)


def test_use_threads_restores_and_nests(fresh):
    torch.set_num_threads(1)
    with cpu.use_threads(None) as n:  # nothing chosen: auto
        assert n == 2 and torch.get_num_threads() == 2
        with cpu.use_threads(None) as inner:  # inside a call: the outer choice
            assert inner == 2
        with cpu.use_threads(1) as inner:  # a number is taken as it is
            assert inner == 1 and torch.get_num_threads() == 1
        assert torch.get_num_threads() == 2
    assert torch.get_num_threads() == 1
    with pytest.raises(RuntimeError), cpu.use_threads(2):
        raise RuntimeError
    assert torch.get_num_threads() == 1  # restored after an exception too
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="threads"), cpu.use_threads(bad):
            pass


def test_set_threads_is_a_process_choice(fresh):
    assert cpu.set_threads(1) == 1
    with cpu.use_threads(None) as n:  # after set_threads: kept, not chosen again
        assert n == 1
    with cpu.use_threads(0) as n:  # 0 asks for auto explicitly
        assert n == 2
    assert torch.get_num_threads() == 1


def test_with_threads_needs_a_keyword_only_threads():
    with pytest.raises(TypeError, match="keyword-only parameter threads"):
        cpu.with_threads(lambda x, threads=None: x)


def _recording_executor(seen):
    def run(vf, tasks, config, region=None, progress=False, desc=""):
        seen.add(torch.get_num_threads())
        return local_executor(vf, tasks, config, region, progress, desc)

    return run


FAST = dict(rollout_config=RolloutConfig(dt=0.01), progress=False, shard_size=256,
            dt_check_samples=0)


def test_verify_and_validate_choose_and_restore(fresh):
    vf = analytic_value_function(SingleIntegrator(mode="avoid", horizon=0.5, radius=0.25))
    torch.set_num_threads(1)
    seen: set[int] = set()
    a = verify(vf, 0.05, 1e-3, executor=_recording_executor(seen), **FAST)
    assert seen == {2} and torch.get_num_threads() == 1  # auto inside, the caller's 1 after
    seen.clear()
    b = verify(vf, 0.05, 1e-3, executor=_recording_executor(seen), threads=1, **FAST)
    assert seen == {1} and torch.get_num_threads() == 1
    def counts(r):
        return [{k: v for k, v in h.items() if k != "seconds"} for h in r.history]

    assert a.delta == b.delta and counts(a) == counts(b)  # the thread count changes nothing here
    torch.set_num_threads(2)
    validate(vf, a, n_samples=2000, domain_samples=2000, progress=False, threads=1)
    assert torch.get_num_threads() == 2


def test_strict_matmul_reads_mkl_cbwr(monkeypatch):
    for value, strict in [("AUTO,STRICT", True), ("AVX2,STRICT", True), ("AVX512_E1,STRICT", True),
                          ("AVX2", False), ("SSE4_2,STRICT", False), ("COMPATIBLE", False)]:
        monkeypatch.setenv("MKL_CBWR", value)
        assert cpu.strict_matmul() is strict, value
    monkeypatch.delenv("MKL_CBWR")
    assert not cpu.strict_matmul()


@pytest.mark.skipif(not torch.backends.mkl.is_available(), reason="torch without MKL")
@pytest.mark.parametrize("how", ["import", "set_threads"])
def test_mkl_runs_without_dynamic_threads(how):
    """MKL's dynamic mode is on by default and only ``torch.set_num_threads`` turns it off; the
    reproducibility conditions need it off. ``MKL_VERBOSE`` reports it per call (``Dyn:0|1``)."""
    code = {
        # hj_envs sets MKL_DYNAMIC=FALSE before the first gemm
        "import": "import hj_envs, torch\n",
        # with MKL_DYNAMIC left TRUE: set_threads of torch's default count still turns it off
        "set_threads": "import torch\nfrom hj_envs.cpu import set_threads\n"
                       "set_threads(torch.get_num_threads())\n",
    }[how] + "a = torch.ones(64, 64)\na @ a\n"
    env = {k: v for k, v in os.environ.items() if k not in ("MKL_CBWR", "MKL_DYNAMIC")}
    env["MKL_VERBOSE"] = "1"
    if how == "set_threads":
        env["MKL_DYNAMIC"] = "TRUE"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=120, check=True).stdout
    calls = [line for line in out.splitlines() if "GEMM" in line]
    assert calls and all("Dyn:0" in line for line in calls), out
    assert all("CNR:AUTO,STRICT" in line for line in calls), out


def test_train_and_certify_episodes_choose_and_restore(fresh, tmp_path):
    import gymnasium as gym

    import hj_envs  # noqa: F401  (registers the env ids)
    from hj_envs import make_system
    from safety_filter.evaluation.episodes import certify_episodes
    from training.config import preset
    from training.loop import train

    torch.set_num_threads(1)
    seen: set[int] = set()

    def policy(obs):
        seen.add(torch.get_num_threads())
        return env.action_space.sample() * 0

    env = gym.make("hj_envs/Dubins3DAvoid-v0", max_episode_steps=5)
    certify_episodes(env, policy, episodes=2, progress=False)
    assert seen == {2} and torch.get_num_threads() == 1  # auto inside, restored after
    sysm = make_system("single-integrator")
    cfg = preset(sysm, "cpu", steps=2, curriculum_steps=1, points=64, kink_points=0, width=8,
                 progress=False, threads=1)
    torch.set_num_threads(2)
    train(sysm, cfg, tmp_path / "run")  # config.threads = 1
    assert torch.get_num_threads() == 2
