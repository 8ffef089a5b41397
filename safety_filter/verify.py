"""Scenario-optimisation verification of a learned value function (Algorithm 1 of Lin & Bansal).

Avoid (the target is unsafe); reach mirrors every inequality (``+inf``, ``<``, min):

    delta_0 = -inf
    for i = 0, ..., M - 1:
        D_i = N states i.i.d. uniform on {x in X : V(x, T) > delta_i}    (rejection sampling)
        roll every x in D_i out under the value-induced policy (safety_filter.rollout)
        if D_i has at most k failures: stop, delta_hat = delta_i     (k = 0 is the paper's algorithm)
        delta_{i+1} = max{ V(x, T) : x in D_i failed }
    else: not converged

The recovered safe set is ``{x in X : V(x, T) > delta_hat}`` (reach: the recovered reach set
``{V(x, T) < delta_hat}``). When the run converges, with probability at least ``1 - beta`` at most a
fraction ``epsilon`` of it (by volume) fails under the policy, hence lies outside the true safe set
(the policy's failure is implied by membership in the true BRT). See :mod:`safety_filter.scenario`
for the sample counts and the exact statement, including the union bound over the ``M`` iterations.

**Sharding.** Each iteration's ``N`` samples are split into fixed shards of ``shard_size`` states;
shard ``j`` of iteration ``i`` draws its own states with a generator seeded from
``SeedSequence(seed, spawn_key=(i, j))``, rejection-samples, rolls out and reports its failure count
and extreme failing value. Results depend only on ``(seed, N, shard_size)``, never on where or in
which order the shards run, so the local executor and the Ray executor
(:mod:`safety_filter.distributed`) give the same ``delta_hat``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from safety_filter.rollout import RolloutConfig, check_dt, rollout
from safety_filter.scenario import (
    _check_k,
    _check_unit,
    clopper_pearson_upper,
    exact_sample_count,
    paper_sample_count,
    run_confidence,
    sample_count,
)

__all__ = [
    "EmptyLevelSetError", "ShardOutcome", "ShardTask", "VerificationResult", "derive_seed",
    "level_mask", "local_executor", "run_shard", "verify",
]

#: default smallest acceptance rate of rejection sampling; below it the level set is treated as
#: numerically empty (its recovered set is then empty and nothing is certified)
MIN_ACCEPTANCE = 1e-3


class EmptyLevelSetError(RuntimeError):
    """Rejection sampling found no state of the requested level set (it is, numerically, empty)."""


def derive_seed(seed: int, *key: int) -> int:
    """A 63-bit seed derived from the run seed and a spawn key (iteration, shard, ...)."""
    ss = np.random.SeedSequence(entropy=int(seed), spawn_key=tuple(int(k) for k in key))
    a, b = ss.generate_state(2, dtype=np.uint32)
    return int((int(a) << 31) ^ int(b)) & ((1 << 63) - 1)


def level_mask(values: torch.Tensor, level: float, mode: str) -> torch.Tensor:
    """Membership of the tested level set: ``V > level`` (avoid) or ``V < level`` (reach)."""
    return values > level if mode == "avoid" else values < level


def check_value_function(vf) -> None:
    """``TypeError`` unless ``vf`` has a system, ``value`` and ``value_and_gradient``."""
    for attr in ("system", "value", "value_and_gradient"):
        if not hasattr(vf, attr):
            raise TypeError(f"value function {type(vf).__name__} has no attribute {attr!r}; "
                            "expected the hj_envs.value.ValueFunction contract")


def _values(vf, x: torch.Tensor, tau: float) -> torch.Tensor:
    with torch.no_grad():
        v = vf.value(x, tau)
    if v.shape != x.shape[:1]:
        raise ValueError(f"value function returned shape {tuple(v.shape)} for {x.shape[0]} states")
    bad = ~torch.isfinite(v)
    if bool(bad.any()):
        raise ValueError(f"value function returned {int(bad.sum())} non-finite (NaN/inf) values "
                         f"of {v.numel()} at tau={tau:g}; first bad state {x[bad][0].tolist()}")
    return v


@dataclass(frozen=True)
class ShardTask:
    """One shard of one iteration: draw ``n`` states from the level set and roll them out."""

    iteration: int
    shard: int
    n: int
    level: float
    seed: int
    dtype: str = "float32"
    device: str = "cpu"
    min_acceptance: float = MIN_ACCEPTANCE


@dataclass
class ShardOutcome:
    """What a shard reports: counts and the extreme learned value among its failures."""

    iteration: int
    shard: int
    n: int
    failures: int
    extreme_failing_value: float | None
    candidates: int
    accepted_candidates: int
    state_steps: int
    seconds: float


def sample_level_set(vf, n: int, level: float, generator: torch.Generator,
                     dtype: torch.dtype, device: torch.device | str,
                     region: Callable[[torch.Tensor], torch.Tensor] | None = None,
                     max_batch: int = 262144, min_acceptance: float = MIN_ACCEPTANCE):
    """Rejection-sample ``n`` states uniform on ``{x in X : V(x, T) > level}`` (reach: ``<``).

    ``X`` is the system's domain box, restricted by ``region(x: [B, n]) -> [B] bool`` when given.
    Raises :class:`EmptyLevelSetError` once more than ``max(n, 100) / min_acceptance`` candidates
    were drawn without finding ``n`` states (the set then holds less than about
    ``min_acceptance`` of the domain). Returns ``(x [n, dim], V(x, T) [n], candidates drawn,
    candidates accepted)``.
    """
    budget = max(n, 100) / float(min_acceptance)
    system = vf.system
    T = system.horizon
    xs, vs = [], []
    have, drawn, accepted = 0, 0, 0
    while have < n:
        need = n - have
        rate = accepted / drawn if accepted else (1.0 if drawn == 0 else 1.0 / (drawn + 1))
        m = int(min(max_batch, max(256, math.ceil(1.2 * need / rate) + 64)))
        cand = system.sample_domain(m, generator=generator, dtype=dtype, device=device)
        drawn += m
        if region is not None:  # V only where the region admits the candidate
            cand = cand[region(cand)]
        v = _values(vf, cand, T)
        keep = level_mask(v, level, system.mode)
        accepted += int(keep.sum())
        xs.append(cand[keep][:need])
        vs.append(v[keep][:need])
        have += int(xs[-1].shape[0])
        if have < n and drawn >= budget:
            raise EmptyLevelSetError(
                f"only {accepted} states with V(x, T) {'>' if system.mode == 'avoid' else '<'} "
                f"{level:.6g} among {drawn} candidates (acceptance below {min_acceptance:g}): "
                "the level set is numerically empty")
    return torch.cat(xs), torch.cat(vs), drawn, accepted


def run_shard(vf, task: ShardTask, config: RolloutConfig,
              region: Callable[[torch.Tensor], torch.Tensor] | None = None) -> ShardOutcome:
    """Execute one :class:`ShardTask` (deterministic in ``task.seed``)."""
    t0 = time.perf_counter()
    dtype = getattr(torch, task.dtype)
    gen = torch.Generator(device=task.device)
    gen.manual_seed(task.seed)
    x, v, drawn, acc = sample_level_set(vf, task.n, task.level, gen, dtype, task.device, region,
                                        min_acceptance=task.min_acceptance)
    res = rollout(vf, x, config)
    fv = v[res.failed]
    if fv.numel() == 0:
        extreme = None
    else:
        extreme = float(fv.max()) if vf.system.mode == "avoid" else float(fv.min())
    return ShardOutcome(task.iteration, task.shard, task.n, int(res.failed.sum()), extreme,
                        drawn, acc, res.state_steps, time.perf_counter() - t0)


Executor = Callable[..., list]


def local_executor(vf, tasks: Sequence[ShardTask], config: RolloutConfig, region=None,
                   progress: bool = True, desc: str = "") -> list[ShardOutcome]:
    """Run shards one after the other in this process (with a tqdm bar)."""
    from tqdm.auto import tqdm  # noqa: PLC0415

    return [run_shard(vf, t, config, region)
            for t in tqdm(tasks, desc=desc, disable=not progress, leave=False)]


class Journal:
    """Append-only JSONL record of finished shards, so an interrupted run resumes where it stopped.

    The first line identifies the run (value-function fingerprint, system, seed, N, shard size,
    rollout settings, k, M); a journal of another run is refused. Each further line is one
    :class:`ShardOutcome` with its task's level. Shards are deterministic in their seeds, so a
    resumed run gives exactly the result of an uninterrupted one.
    """

    def __init__(self, path, header: dict):
        import json  # noqa: PLC0415
        from pathlib import Path  # noqa: PLC0415

        self.path, self.header, self.done = Path(path), header, {}
        self._json = json
        if self.path.exists() and self.path.stat().st_size > 0:
            lines = self.path.read_text().splitlines()
            head = json.loads(lines[0])
            if head != json.loads(json.dumps(header)):
                raise ValueError(f"journal {self.path} belongs to another run: {head}")
            for line in lines[1:]:
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    break  # a torn last line from an interrupted write
                level = rec.pop("level")
                self.done[(rec["iteration"], rec["shard"], repr(float(level)))] = ShardOutcome(**rec)
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.path.write_text(json.dumps(header) + "\n")

    def get(self, task: ShardTask) -> ShardOutcome | None:
        return self.done.get((task.iteration, task.shard, repr(float(task.level))))

    def add(self, task: ShardTask, out: ShardOutcome) -> None:
        rec = dict(out.__dict__, level=task.level)
        with open(self.path, "a") as fh:
            fh.write(self._json.dumps(rec) + "\n")
            fh.flush()


def _journaled(executor, journal: Journal | None):
    if journal is None:
        return executor

    def run(vf, tasks, config, region=None, progress=True, desc=""):
        have = {t.shard: journal.get(t) for t in tasks}
        todo = [t for t in tasks if have[t.shard] is None]
        outs = [o for o in have.values() if o is not None]
        if todo:
            if executor is local_executor:  # record shard by shard
                from tqdm.auto import tqdm  # noqa: PLC0415

                for t in tqdm(todo, desc=desc, disable=not progress, leave=False):
                    o = run_shard(vf, t, config, region)
                    journal.add(t, o)
                    outs.append(o)
            else:
                new = executor(vf, todo, config, region, progress, desc)
                task_of = {t.shard: t for t in todo}  # match by shard, whatever the order
                for o in new:
                    journal.add(task_of[o.shard], o)
                outs.extend(new)
        return sorted(outs, key=lambda o: o.shard)

    return run


def _fmt(v: float) -> str:
    return f"{v:.6g}"


@dataclass
class VerificationResult:
    """The outcome of :func:`verify` (and the content of a certificate).

    Attributes:
        delta: ``delta_hat``; the recovered set is ``{V(x, T) > delta}`` (reach: ``<``). When not
            converged it is the algorithm's last update, which carries **no** guarantee.
        converged: an iteration found at most ``robust_k`` failures (``certified`` iff True).
        status: ``"converged"``, ``"not_converged"`` or ``"empty"`` (level set numerically empty).
        history: per iteration: level tested, samples, failures, next delta, candidates drawn,
            acceptance rate, state-steps, seconds.
        confidence_bound: ``M * P[Bin(N, eps) <= k]``, the bound on the run's error probability.
        fallback: when not converged, the guarantee that the last *tested* level does carry: its
            failure fraction is at most the one-sided Clopper-Pearson bound at confidence ``1 - beta``.
        dt_check: halving-dt comparison on a subsample (of the domain by default).
    """

    delta: float
    converged: bool
    status: str
    epsilon: float
    beta: float
    n_samples: int
    sample_method: str
    robust_k: int
    max_iterations: int
    seed: int
    shard_size: int
    rollout: dict
    history: list[dict]
    confidence_bound: float
    final_failures: int | None
    fallback: dict | None
    dt_check: dict | None
    mode: str
    horizon: float
    system_spec: dict
    value_fingerprint: dict
    elapsed_s: float
    executor: str = "local"
    extra: dict = field(default_factory=dict)

    @property
    def certified(self) -> bool:
        """True only for a converged run (non-convergence is never a guarantee)."""
        return self.converged and self.status == "converged"

    @property
    def iterations(self) -> int:
        return len(self.history)

    @property
    def guarantee(self) -> str:
        """The statement this result supports, in words."""
        T = self.horizon
        if self.mode == "avoid":
            rec, bad = (f"{{x in domain : V(x, T={T:g}) > {_fmt(self.delta)}}}",
                        "enters the unsafe target within the horizon")
        else:
            rec, bad = (f"{{x in domain : V(x, T={T:g}) < {_fmt(self.delta)}}}",
                        "fails to reach the goal within the horizon")
        rollout_s = (f"{self.rollout['integrator']} integration, dt={self.rollout['dt']:g}")
        if self.certified:
            kk = ("no failure" if self.robust_k == 0 else
                  f"{self.final_failures} failures (at most k={self.robust_k} allowed)")
            dt_note = ""
            if self.dt_check and not self.dt_check["passed"]:
                d = self.dt_check
                dt_note = (f" WARNING: the dt check failed ({d['changed']} of {d['states']} "
                           f"failure flags changed at dt/2, tolerance {d['tolerance']:g}): the "
                           "statement is about the discretised rollouts and may not carry over to "
                           "the continuous-time system.")
            return (
                f"With probability at least 1 - {self.beta:g} over the verification samples, at "
                f"most a fraction {self.epsilon:g} (by volume) of the recovered "
                f"{'safe' if self.mode == 'avoid' else 'reach'} set {rec} {bad} under the "
                f"value-induced policy ({rollout_s}); the states inside it that truly lie "
                f"{'in the backward reachable tube' if self.mode == 'avoid' else 'outside the reach set'}"
                f" are among those. Basis: the final iteration drew "
                f"N={self.n_samples} i.i.d. states of that set and saw {kk}; binomial tail with a "
                f"union bound over M={self.max_iterations} iterations gives error probability <= "
                f"{self.confidence_bound:.3g} <= beta.{dt_note}")
        if self.status == "empty":
            return ("NO GUARANTEE at the requested level: the level set to be tested is "
                    "numerically empty, so the recovered set is (treated as) empty.")
        fb = self.fallback or {}
        tail = ""
        if fb:
            tail = (f" The last tested level {_fmt(fb['level'])} (set "
                    f"{'V >' if self.mode == 'avoid' else 'V <'} {_fmt(fb['level'])}) showed "
                    f"{fb['failures']} failures in {fb['samples']} samples; its failure fraction is "
                    f"at most {fb['epsilon']:.3g} with confidence 1 - {self.beta:g} (one-sided "
                    f"Clopper-Pearson), a weaker certified level than epsilon={self.epsilon:g}.")
        return (f"NOT CONVERGED after {self.iterations} iterations: no (epsilon={self.epsilon:g}, "
                f"beta={self.beta:g}) guarantee holds for delta={_fmt(self.delta)}.{tail}")

    def recovered_mask(self, vf, x: torch.Tensor) -> torch.Tensor:
        """``[B, n] -> [B]`` bool: membership of the recovered set (all False unless certified)."""
        if not self.certified:
            return torch.zeros(x.shape[0], dtype=torch.bool, device=x.device)
        return level_mask(_values(vf, x, self.horizon), self.delta, self.mode)

    # ------------------------------------------------------------------ certificate
    def to_dict(self) -> dict:
        from safety_filter.certificate import result_to_dict  # noqa: PLC0415

        return result_to_dict(self)

    def to_json(self, path=None) -> str:
        """The certificate as JSON text; written atomically to ``path`` when given."""
        from safety_filter.certificate import write_certificate  # noqa: PLC0415

        return write_certificate(self, path)

    def summary(self) -> str:
        lines = [f"delta_hat = {_fmt(self.delta)}  ({self.status}, {self.iterations} iterations, "
                 f"N = {self.n_samples}, {self.sample_method} bound, k = {self.robust_k})"]
        for h in self.history:
            lines.append(f"  it {h['iteration']}: level {_fmt(h['level'])}, failures "
                         f"{h['failures']}/{h['samples']}, acceptance {h['acceptance_rate']:.3f}, "
                         f"{h['seconds']:.1f} s")
        if self.dt_check:
            d = self.dt_check
            lines.append(f"  dt check: {d['changed']}/{d['states']} flags changed at dt/2 "
                         f"(tolerance {d['tolerance']:g}): {'passed' if d['passed'] else 'FAILED'}")
        lines.append(self.guarantee)
        return "\n".join(lines)


def _jsonable(d: dict) -> dict:
    from safety_filter.certificate import _enc  # noqa: PLC0415

    return _enc(dict(d))


def _resolve_executor(executor) -> tuple[Executor, str]:
    if executor is None or executor == "local":
        return local_executor, "local"
    if executor == "ray":
        from safety_filter.distributed import RayExecutor  # noqa: PLC0415

        return RayExecutor(), "ray"
    if callable(executor):
        return executor, getattr(executor, "name", type(executor).__name__)
    raise ValueError(f"executor must be 'local', 'ray' or a callable, got {executor!r}")


def shard_tasks(n: int, shard_size: int, iteration: int, level: float, seed: int,
                dtype: torch.dtype, device, min_acceptance: float = MIN_ACCEPTANCE
                ) -> list[ShardTask]:
    """Split ``n`` samples into shards of ``shard_size`` (the last one smaller)."""
    sizes = [shard_size] * (n // shard_size) + ([n % shard_size] if n % shard_size else [])
    dname = str(dtype).replace("torch.", "")
    return [ShardTask(iteration, j, s, float(level), derive_seed(seed, iteration, j), dname,
                      str(device), float(min_acceptance)) for j, s in enumerate(sizes)]


def verify(
    vf,
    epsilon: float = 1e-3,
    beta: float = 1e-16,
    seed: int = 0,
    *,
    n_samples: int | None = None,
    exact_n: bool = False,
    robust_k: int = 0,
    max_iterations: int = 20,
    rollout_config: RolloutConfig | None = None,
    shard_size: int = 8192,
    executor: str | Executor | None = "local",
    dt_check_samples: int = 2000,
    dt_tolerance: float = 0.01,
    dt_check_on: str = "domain",
    system=None,
    region: Callable[[torch.Tensor], torch.Tensor] | None = None,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
    progress: bool = True,
    journal: str | None = None,
    min_acceptance: float = MIN_ACCEPTANCE,
) -> VerificationResult:
    """Run Algorithm 1 (see the module docstring) on ``vf`` and return a :class:`VerificationResult`.

    Args:
        vf: a value function (``hj_envs.value.ValueFunction`` contract) with its ``system``.
        epsilon, beta: violation level and confidence parameter, both in ``(0, 1)``.
        seed: run seed; shard seeds derive from it.
        n_samples: ``N`` per iteration; default from the bound. Checked against the guarantee.
        exact_n: size ``N`` by the exact binomial tail (with union over ``max_iterations``)
            instead of the paper's ``(2/eps)(ln(1/beta) + 1)``.
        robust_k: accept up to ``k`` failures in the final sample (``N`` from the binomial tail).
        max_iterations: ``M``.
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
        device, dtype: where and in which precision samples and rollouts run.
        min_acceptance: rejection-sampling acceptance below which a level set counts as
            numerically empty (status ``"empty"``, nothing certified).
        journal: path of a JSONL file recording finished shards; a rerun with the same
            arguments resumes from it (see :class:`Journal`).
    """
    t_start = time.perf_counter()
    eps, b = _check_unit("epsilon", epsilon), _check_unit("beta", beta)
    k = _check_k(robust_k)
    check_value_function(vf)
    if system is not None and not vf.system.same_as(system):
        raise ValueError(f"the value function's system {vf.system.spec()} is not the system "
                         f"verification was asked for, {system.spec()}")
    if isinstance(max_iterations, bool) or int(max_iterations) < 1:
        raise ValueError(f"max_iterations must be >= 1, got {max_iterations}")
    M = int(max_iterations)
    if not (0 < float(min_acceptance) <= 1):
        raise ValueError(f"min_acceptance must be in (0, 1], got {min_acceptance}")
    if dt_check_on not in ("domain", "recovered"):
        raise ValueError(f"dt_check_on must be 'domain' or 'recovered', got {dt_check_on!r}")
    if int(shard_size) < 1:
        raise ValueError(f"shard_size must be >= 1, got {shard_size}")
    config = rollout_config or RolloutConfig()
    config.steps(vf.system.horizon)  # dt must divide the horizon
    method = "exact" if (exact_n or k > 0) else "paper"
    if n_samples is None:
        N = sample_count(eps, b, method, k, M)
    else:
        if isinstance(n_samples, bool) or int(n_samples) != n_samples or n_samples < 1:
            raise ValueError(f"n_samples must be a positive integer, got {n_samples!r}")
        N = int(n_samples)
        method = "given"
        conf = run_confidence(N, eps, k, M)
        if conf > b:
            need = exact_sample_count(eps, b, k, M)
            raise ValueError(
                f"N={N} is too small for epsilon={eps:g}, beta={b:g}, k={k}, M={M}: the binomial "
                f"tail gives error probability {conf:.3g} > beta; need N >= {need} "
                f"(paper bound: {paper_sample_count(eps, b)})")
    run_exec, exec_name = _resolve_executor(executor)
    if journal is not None:
        header = {"value_function": _jsonable(vf.fingerprint()), "system": vf.system.spec(),
                  "seed": int(seed), "n_samples": N, "shard_size": int(shard_size),
                  "rollout": config.to_dict(), "robust_k": k, "max_iterations": M,
                  "dtype": str(dtype), "device": str(device), "region": region is not None}
        run_exec = _journaled(run_exec, Journal(journal, header))
    system_ = vf.system
    mode = system_.mode
    level = -math.inf if mode == "avoid" else math.inf
    history: list[dict] = []
    status, converged, final_failures = "not_converged", False, None
    last_tested = None
    for i in range(M):
        t0 = time.perf_counter()
        tasks = shard_tasks(N, int(shard_size), i, level, seed, dtype, device, min_acceptance)
        try:
            outs = run_exec(vf, tasks, config, region, progress, f"verify it {i}")
        except EmptyLevelSetError:
            status = "empty"
            history.append({"iteration": i, "level": level, "samples": 0, "failures": 0,
                            "next_delta": None, "candidates": None, "acceptance_rate": 0.0,
                            "state_steps": 0, "seconds": time.perf_counter() - t0})
            break
        outs = sorted(outs, key=lambda o: o.shard)
        failures = sum(o.failures for o in outs)
        cands = sum(o.candidates for o in outs)
        acc = sum(o.accepted_candidates for o in outs)
        extremes = [o.extreme_failing_value for o in outs if o.extreme_failing_value is not None]
        rec = {"iteration": i, "level": level, "samples": N, "failures": failures,
               "next_delta": None, "candidates": cands,
               "acceptance_rate": acc / cands if cands else 0.0,
               "state_steps": sum(o.state_steps for o in outs),
               "seconds": time.perf_counter() - t0}
        history.append(rec)
        if progress:
            from tqdm.auto import tqdm  # noqa: PLC0415

            tqdm.write(f"[verify] iteration {i}: level {_fmt(level)}, {failures} failures in {N} "
                       f"samples, acceptance {rec['acceptance_rate']:.3f}, {rec['seconds']:.1f} s")
        last_tested = (level, failures)
        if failures <= k:
            status, converged, final_failures = "converged", True, failures
            break
        level = max(extremes) if mode == "avoid" else min(extremes)
        rec["next_delta"] = level
    fallback = None
    if status == "not_converged" and last_tested is not None:
        lv, f = last_tested
        fallback = {"level": lv, "failures": f, "samples": N,
                    "epsilon": clopper_pearson_upper(f, N, b), "beta": b}
    dt_info = None
    if dt_check_samples and status != "empty":
        gen = torch.Generator(device=device)
        gen.manual_seed(derive_seed(seed, 1_000_000))
        if dt_check_on == "domain":
            test_level = -math.inf if mode == "avoid" else math.inf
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
    return VerificationResult(
        delta=float(level), converged=converged, status=status, epsilon=eps, beta=b,
        n_samples=N, sample_method=method, robust_k=k, max_iterations=M, seed=int(seed),
        shard_size=int(shard_size), rollout=config.to_dict(), history=history,
        confidence_bound=run_confidence(N, eps, k, M), final_failures=final_failures,
        fallback=fallback, dt_check=dt_info, mode=mode, horizon=float(system_.horizon),
        system_spec=system_.spec(), value_fingerprint=dict(vf.fingerprint()),
        elapsed_s=time.perf_counter() - t_start, executor=exec_name,
        extra={"dtype": str(dtype).replace("torch.", ""), "device": str(device)},
    )
