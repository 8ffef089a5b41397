"""A validation with ``journal=`` resumes after an interruption, in either phase, to exactly the
figures of an uninterrupted run, without redoing the finished chunks; a journal of another run is
refused."""

import importlib
from dataclasses import asdict

import pytest

from hj_envs.systems import SingleIntegrator, analytic_value_function
from safety_filter.verification.rollout import RolloutConfig

# the module (the package exports a function of the same name)
val = importlib.import_module("safety_filter.verification.validate")

# a level below the truth, so that the recovered set holds failing states (failures > 0)
KW = dict(n_samples=3000, domain_samples=2000, chunk=500, seed=4,
          rollout_config=RolloutConfig(dt=0.05), progress=False)
DELTA = -0.05


@pytest.fixture(scope="module")
def vf():
    return analytic_value_function(SingleIntegrator(mode="avoid", horizon=0.5))


def _figures(report) -> dict:
    d = asdict(report)
    d.pop("seconds")
    return d


def _interrupted(monkeypatch, vf, journal, after: int) -> None:
    """Run until ``after`` rollouts are done, then raise as a Ctrl-C would."""
    real, calls = val.rollout, []

    def stop_after(*a, **k):
        if len(calls) == after:
            raise KeyboardInterrupt
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(val, "rollout", stop_after)
    with pytest.raises(KeyboardInterrupt):
        val.validate(vf, DELTA, journal=str(journal), **KW)
    monkeypatch.setattr(val, "rollout", real)


@pytest.mark.parametrize("after", [2, 8])  # 6 chunks in the set phase, then 4 in the domain
def test_resumed_validation_gives_the_uninterrupted_figures(vf, tmp_path, monkeypatch, after):
    whole = val.validate(vf, DELTA, **KW)
    assert whole.failures > 0  # the comparison covers the failure count
    journal = tmp_path / "validate.json"
    _interrupted(monkeypatch, vf, journal, after)
    real, calls = val.rollout, []

    def counting(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(val, "rollout", counting)
    resumed = val.validate(vf, DELTA, journal=str(journal), **KW)
    assert _figures(resumed) == _figures(whole)
    assert len(calls) == 10 - after  # only the chunks not yet done were rolled out


def test_a_journal_of_another_run_is_refused(vf, tmp_path, monkeypatch):
    journal = tmp_path / "validate.json"
    _interrupted(monkeypatch, vf, journal, 2)
    with pytest.raises(ValueError, match="belongs to another run"):
        val.validate(vf, 0.05, journal=str(journal), **KW)
    (tmp_path / "other.json").write_text('{"schema": "something else"}')
    with pytest.raises(ValueError, match="not a validation journal"):
        val.validate(vf, DELTA, journal=str(tmp_path / "other.json"), **KW)
