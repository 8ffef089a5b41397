"""Scenario-optimisation verification of a learned value function (Algorithm 1 of Lin & Bansal).

Avoid (the target is unsafe); reach mirrors every inequality (``+inf``, ``<``, min):

    delta_0 = -inf
    for i = 0, ..., M - 1:
        D_i = N states i.i.d. uniform on {x in X : V(x, T) > delta_i}    (rejection sampling)
        roll every x in D_i out under the value-induced policy (safety_filter.verification.rollout)
        if D_i has at most k failures: stop, delta_hat = delta_i     (k = 0 is the paper's algorithm)
        delta_{i+1} = max{ V(x, T) : x in D_i failed }
    else: not converged

That is ``method="paper"``. The default ``method="pilot"`` tests the same monotone sequence of
levels with small pilot samples (uniform on the level set, then on the band just above the
level), which only propose levels, and certifies with one full confirming
test on fresh samples, sized by the exact binomial tail with a union bound over the ``M``
confirming tests (:mod:`safety_filter.verification.algorithm`,
:func:`safety_filter.verification.scenario.confirm_plan`).

The recovered safe set is ``{x in X : V(x, T) > delta_hat}`` (reach: the recovered reach set
``{V(x, T) < delta_hat}``). When the run converges, with probability at least ``1 - beta`` at most a
fraction ``epsilon`` of it (by volume) fails under the policy, hence lies outside the true safe set
(the policy's failure is implied by membership in the true BRT). See
:mod:`safety_filter.verification.scenario`
for the sample counts and the exact statements.

The work is split into modules that each hold one part: sampling of level sets and bands
(:mod:`safety_filter.verification.sampling`), shards (:mod:`safety_filter.verification.shards`), the shard
journal
(:mod:`safety_filter.verification.journal`), executors (:mod:`safety_filter.verification.executors`,
:mod:`safety_filter.verification.distributed`), the two methods
(:mod:`safety_filter.verification.algorithm`) and the result
(:mod:`safety_filter.verification.result`); this module is the entry point and re-exports their names.

**Sharding.** Each test's samples are split into fixed shards of ``shard_size`` states; shard ``j``
of iteration ``i`` draws its own states with a generator seeded from
``SeedSequence(seed, spawn_key=(i, j))`` (pilot method: ``(100, i, j)``, ``i`` counting pilots and
confirming tests), so results depend only on ``(seed, N, shard_size)`` and the method's settings,
never on where or in which order the shards run: the local executor and the Ray executor give the
same ``delta_hat``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import torch

from hj_envs.cpu import with_threads
from safety_filter.verification.algorithm import TestContext, run_paper, run_pilot, start_level
from safety_filter.verification.executors import Executor, local_executor, resolve_executor
from safety_filter.verification.journal import Journal, journaled
from safety_filter.verification.result import VerificationResult, _fmt
from safety_filter.verification.rollout import RolloutConfig, check_dt
from safety_filter.verification.sampling import (
    MIN_ACCEPTANCE,
    EmptyLevelSetError,
    _values,
    check_value_function,
    derive_seed,
    level_mask,
    sample_level_set,
    set_mask,
)
from safety_filter.verification.scenario import (
    _check_k,
    _check_unit,
    clopper_pearson_upper,
    confirm_plan,
    exact_sample_count,
    paper_sample_count,
    run_confidence,
    sample_count,
)
from safety_filter.verification.shards import ShardOutcome, ShardTask, run_shard, shard_tasks

__all__ = [
    "METHODS", "EmptyLevelSetError", "Executor", "Journal", "ShardOutcome", "ShardTask",
    "VerificationResult", "derive_seed", "level_mask", "local_executor", "method_arguments",
    "run_shard",
    "sample_level_set", "set_mask", "shard_tasks", "verify",
]

#: verification methods: the cheaper default first
METHODS = ("pilot", "paper")

#: default ``M`` (tests that may end the run) of each method
DEFAULT_MAX_ITERATIONS = {"paper": 20, "pilot": 8}

# names kept for importers of the former single module
_resolve_executor = resolve_executor
_journaled = journaled
_unused = (_values, check_value_function, _fmt)


def method_arguments(cert) -> dict:
    """The :func:`verify` keywords of a certificate's method (a certificate dict or a
    :class:`VerificationResult`): ``method`` (``"paper"`` for certificates from before the field)
    and, for ``"pilot"``, ``pilot_samples``, ``max_pilots``, ``slack`` and ``focus``; with the
    rest of its record (seed, N, k, M, shard size, rollout settings) they repeat its run."""
    get = cert.get if isinstance(cert, dict) else (lambda k, d=None: getattr(cert, k, d))
    method = get("method") or "paper"
    kw = {"method": method}
    if method == "pilot":
        c = get("confirm") or {}
        kw.update(pilot_samples=int(c["pilot_samples"]), max_pilots=int(c["max_pilots"]),
                  slack=float(c["slack"]), focus=float(c.get("focus", 0.0)))
    return kw


def _jsonable(d: dict) -> dict:
    from safety_filter.trust.certificate import encode  # noqa: PLC0415

    return encode(dict(d))


@with_threads
def verify(
    vf,
    epsilon: float = 1e-3,
    beta: float = 1e-16,
    seed: int = 0,
    *,
    method: str = "pilot",
    n_samples: int | None = None,
    exact_n: bool = False,
    robust_k: int = 0,
    max_iterations: int | None = None,
    pilot_samples: int | None = None,
    max_pilots: int = 50,
    slack: float = 0.01,
    focus: float = 0.005,
    rollout_config: RolloutConfig | None = None,
    shard_size: int = 8192,
    executor: str | Executor | None = "local",
    dt_check_samples: int = 2000,
    dt_tolerance: float = 0.01,
    dt_check_on: str = "domain",
    system=None,
    region: Callable[[torch.Tensor], torch.Tensor] | None = None,
    fixed: dict[str, float] | None = None,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
    progress: bool = True,
    journal: str | None = None,
    min_acceptance: float = MIN_ACCEPTANCE,
    threads: int | None = None,
) -> VerificationResult:
    """Run Algorithm 1 (see the module docstring) on ``vf`` and return a :class:`VerificationResult`.

    Args:
        vf: a value function (``hj_envs.value.ValueFunction`` contract) with its ``system``.
        epsilon, beta: violation level and confidence parameter, both in ``(0, 1)``.
        seed: run seed; shard seeds derive from it.
        method: ``"pilot"`` (default: pilot tests locate the level, one confirming test of
            ``N`` fresh samples certifies it; :mod:`safety_filter.verification.algorithm`) or ``"paper"``
            (every iteration draws ``N``; the published algorithm, for reproducing the paper).
        n_samples: ``N`` per iteration (paper) or per confirming test (pilot); default from the
            bound. Checked against the guarantee.
        exact_n: paper method: size ``N`` by the exact binomial tail (with union over
            ``max_iterations``) instead of the paper's ``(2/eps)(ln(1/beta) + 1)``. The pilot
            method always uses the exact tail.
        robust_k: accept up to ``k`` failures in the final sample (``N`` from the binomial tail;
            sampling and discarding). Levels are then proposed so that the final test expects
            about ``k / 2`` failures (:func:`safety_filter.verification.algorithm.proposal_rank`) rather than
            none, which is what lets the discards keep more of the set.
        max_iterations: ``M``, the tests that may end the run and so enter the union bound:
            iterations (paper, default 20) or confirming tests (pilot, default 8; pilots are not
            counted, they cannot end the run).
        pilot_samples: states per pilot test (pilot method; default ``max(64, ceil(N / 16))``).
        max_pilots: pilot tests of one kind in a row before the next step is taken anyway.
        focus: pilot method: after a clean uniform pilot, pilots on the band just above the
            level that holds about this share of the level set (where the largest failing values
            lie) refine the level before the confirming test (``ceil(pilot_samples / 4)`` states
            each); 0: uniform pilots only.
        slack: pilot method: ``eta``, the largest volume fraction of the tested set that may lie
            between the tested level and delta-hat (the confirming test is made at
            ``eps (1 - eta)``; :func:`~safety_filter.verification.scenario.confirm_plan`). 0: a confirming
            test must see at most ``k`` failures.
        rollout_config: integrator, dt, batch size, shortcuts.
        shard_size: states per shard (part of the result's identity: same seed and shard size,
            same delta_hat on any executor).
        executor: ``"local"``, ``"ray"`` or a callable ``(vf, tasks, config, region, progress, desc)``.
        dt_check_samples: states re-run at ``dt / 2`` (0 to skip); the fraction whose failure
            flag changes must stay within ``dt_tolerance`` (else a warning, and the certificate
            and the guarantee say so).
        dt_check_on: ``"domain"`` (uniform on ``X``, where the failure boundary lies: the
            sensitive test) or ``"recovered"`` (uniform on the final level set).
        system: if given, must be the same system as ``vf.system`` (else ``ValueError``).
        region: optional restriction of the domain ``X`` (``[B, n] -> [B]`` bool), e.g. a bin.
        fixed: ``{name: value}`` of parameter dimensions to hold fixed (one layout of a
            parameterised system): the run verifies the slice
            (:class:`hj_envs.slices.SlicedValueFunction`), so states are sampled, rolled out and
            certified on that layout alone, and the certificate is for it (its system is the
            slice and the value fingerprint names the fixed values). Without it, the
            certificate of a parameterised system is the joint one: states and parameters
            drawn together, the statement about their joint distribution.
        device, dtype: where and in which precision samples and rollouts run.
        min_acceptance: rejection-sampling acceptance below which a level set counts as
            numerically empty (status ``"empty"``, nothing certified).
        journal: path of a JSONL file recording finished shards; a rerun with the same
            arguments resumes from it (see :class:`Journal`).
        threads: torch CPU threads of the run, chosen as ``hjr verify`` does: ``None``
            (default) or ``0``: the cores idle now (:func:`hj_envs.cpu.auto_threads`; ``None``
            keeps a count the process chose with :func:`hj_envs.cpu.set_threads`); a positive
            number: that many. The caller's count is restored afterwards.
    """
    t_start = time.perf_counter()
    eps, b = _check_unit("epsilon", epsilon), _check_unit("beta", beta)
    k = _check_k(robust_k)
    check_value_function(vf)
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if system is not None and not vf.system.same_as(system):
        raise ValueError(f"the value function's system {vf.system.spec()} is not the system "
                         f"verification was asked for, {system.spec()}")
    if fixed:  # one layout: verify the slice (its system and fingerprint name the layout)
        from hj_envs.slices import SlicedValueFunction

        vf = SlicedValueFunction(vf, fixed)
    if max_iterations is None:
        max_iterations = DEFAULT_MAX_ITERATIONS[method]
    if isinstance(max_iterations, bool) or int(max_iterations) < 1:
        raise ValueError(f"max_iterations must be >= 1, got {max_iterations}")
    M = int(max_iterations)
    if not (0 < float(min_acceptance) <= 1):
        raise ValueError(f"min_acceptance must be in (0, 1], got {min_acceptance}")
    if dt_check_on not in ("domain", "recovered"):
        raise ValueError(f"dt_check_on must be 'domain' or 'recovered', got {dt_check_on!r}")
    if int(shard_size) < 1:
        raise ValueError(f"shard_size must be >= 1, got {shard_size}")
    if n_samples is not None and (isinstance(n_samples, bool) or int(n_samples) != n_samples
                                  or n_samples < 1):
        raise ValueError(f"n_samples must be a positive integer, got {n_samples!r}")
    config = rollout_config or RolloutConfig()
    config.steps(vf.system.horizon)  # dt must divide the horizon
    plan = None
    if method == "paper":
        sample_method = "exact" if (exact_n or k > 0) else "paper"
        if n_samples is None:
            N = sample_count(eps, b, sample_method, k, M)
        else:
            N = int(n_samples)
            sample_method = "given"
            conf = run_confidence(N, eps, k, M)
            if conf > b:
                need = exact_sample_count(eps, b, k, M)
                raise ValueError(
                    f"N={N} is too small for epsilon={eps:g}, beta={b:g}, k={k}, M={M}: the "
                    f"binomial tail gives error probability {conf:.3g} > beta; need N >= {need} "
                    f"(paper bound: {paper_sample_count(eps, b)})")
    else:
        plan = confirm_plan(eps, b, k, M, slack, None if n_samples is None else int(n_samples))
        N, sample_method = plan.n, ("exact" if n_samples is None else "given")
        if pilot_samples is None:
            pilot_samples = max(64, math.ceil(N / 16))
        if isinstance(pilot_samples, bool) or int(pilot_samples) < 1:
            raise ValueError(f"pilot_samples must be a positive integer, got {pilot_samples!r}")
        if isinstance(max_pilots, bool) or int(max_pilots) < 0:
            raise ValueError(f"max_pilots must be an integer >= 0, got {max_pilots!r}")
        if not (0.0 <= float(focus) < 1.0):
            raise ValueError(f"focus must lie in [0, 1), got {focus!r}")
    run_exec, exec_name = resolve_executor(executor)
    if journal is not None:
        header = {"value_function": _jsonable(vf.fingerprint()), "system": vf.system.spec(),
                  "seed": int(seed), "n_samples": N, "shard_size": int(shard_size),
                  "rollout": config.to_dict(), "robust_k": k, "max_iterations": M,
                  "dtype": str(dtype), "device": str(device), "region": region is not None}
        if plan is not None:  # the paper method's header is unchanged
            header.update(method="pilot", pilot_samples=int(pilot_samples),
                          max_pilots=int(max_pilots), slack=plan.slack, focus=float(focus))
        run_exec = journaled(run_exec, Journal(journal, header))
    system_ = vf.system
    mode = system_.mode
    ctx = TestContext(vf, run_exec, config, int(seed), int(shard_size), dtype, device, region,
                      float(min_acceptance), progress)
    if plan is None:
        out = run_paper(ctx, N, k, M)
        confirm = None
    else:
        out = run_pilot(ctx, plan, int(pilot_samples), int(max_pilots), focus=float(focus))
        confirm = dict(plan.to_dict(), pilot_samples=int(pilot_samples),
                       max_pilots=int(max_pilots), **out.extra, **(out.confirm or {}))
    level, status = out.level, out.status
    last_tested = out.last_tested
    fallback = None
    if status == "not_converged" and last_tested is not None:
        lv, f, n_last = last_tested
        fallback = {"level": lv, "failures": f, "samples": n_last,
                    "epsilon": clopper_pearson_upper(f, n_last, b), "beta": b}
    dt_info = None
    if dt_check_samples and status != "empty":
        gen = torch.Generator(device=device)
        gen.manual_seed(derive_seed(seed, 1_000_000))
        if dt_check_on == "domain" or last_tested is None:
            test_level = start_level(mode)
        else:
            test_level = level if status != "not_converged" else last_tested[0]
        try:
            xs, _, _, _ = sample_level_set(vf, int(dt_check_samples), test_level, gen, dtype,
                                           device, region, min_acceptance=min_acceptance)
            dt_info = check_dt(vf, xs, config, dt_tolerance)
            dt_info["sampled_from"] = dt_check_on
        except EmptyLevelSetError:
            dt_info = None
        if dt_info is not None and not dt_info["passed"]:
            import warnings  # noqa: PLC0415

            warnings.warn(f"dt check failed: {dt_info['changed']} of {dt_info['states']} failure "
                          f"flags changed when halving dt={config.dt:g}", stacklevel=2)
    bound = run_confidence(N, eps, k, M) if plan is None else plan.bound
    return VerificationResult(
        delta=float(level), converged=out.converged, status=status, epsilon=eps, beta=b,
        n_samples=N, sample_method=sample_method, robust_k=k, max_iterations=M, seed=int(seed),
        shard_size=int(shard_size), rollout=config.to_dict(), history=out.history,
        confidence_bound=bound, final_failures=out.final_failures,
        fallback=fallback, dt_check=dt_info, mode=mode, horizon=float(system_.horizon),
        system_spec=system_.spec(), value_fingerprint=dict(vf.fingerprint()),
        elapsed_s=time.perf_counter() - t_start, executor=exec_name, method=method,
        confirm=confirm, extra={"dtype": str(dtype).replace("torch.", ""), "device": str(device)},
    )
