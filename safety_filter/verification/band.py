"""Band certificates: a guarantee for the part of the recovered set where the filter acts.

A certificate bounds the failing fraction of the whole recovered set ``S = {V(x, T) > delta}``
(avoid) by volume. The safety filter (:class:`~safety_filter.integrations.wrapper.SafetyFilterWrapper`) starts
its backup plans at the last state whose look-ahead passed, a state with
``V(x, T) > delta + margin`` whose next look-ahead fell to at most ``delta + margin``; such a state
lies in the *band*

    B(delta, w) = {x in X : delta < V(x, T) <= delta + w},   w = margin + max one-step drop of V

(reach mirrored: ``{delta - w <= V(x, T) < delta}`` with the largest one-step rise), the part of
``S`` next to its boundary, where value errors concentrate. A band certificate bounds the failing
fraction of ``B`` with samples of ``B`` alone:

* at ``delta_hat``: ``N_b`` fresh i.i.d. states of ``B(delta_hat, w)`` (rejection sampling) are
  rolled out with the certificate's settings; ``f`` failures give the one-sided Clopper-Pearson
  bound on its failing fraction at confidence ``1 - beta`` (``bound_at_delta``), beside the whole
  set's ``epsilon``;
* if ``f > k`` (the band fails more often than the ``(eps_b, beta)`` statement allows), the
  filter's level is raised inside the band rather than the failure hidden: Algorithm 1 restricted
  to bands, ``L <- max failing V`` and a fresh band ``B(L, w)``, until a band shows at most ``k``
  failures in ``N_b`` states; ``N_b`` is the smallest with ``M_b P[Bin(N_b, eps_b) <= k] <= beta``
  (union over the ``M_b`` band tests). The filter then switches at ``filter_delta = L`` instead of
  ``delta_hat`` (:func:`filter_level`).

Together with the certificate (probability ``1 - beta`` each, ``1 - 2 beta`` jointly): at most
``epsilon`` of ``S`` fails, and at most ``eps_b`` (``bound_at_delta`` at ``delta_hat``) of the band
where the filter's plans start. Both are statements by volume: an agent's plans start at states it
chooses, not uniform ones; :func:`safety_filter.evaluation.episodes.certify_episodes` bounds a given agent's
episodes.

Shipped certificates are sealed and signed, so a band for them is a separate file
``<name>.band.json`` beside the certificate, bound to the weights, the system and the
certificate's digest and ``delta`` (:func:`write_band`, :func:`load_band`; the record format is
:mod:`safety_filter.trust.bands`). Band files are sealed and signed like certificates and read
under the same trust policy (:mod:`safety_filter.trust.policy`): a band file bound to a shipped
model's weights, or in the shipped directory, must carry a trusted signature.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from safety_filter.trust.bands import BAND_SCHEMA, BAND_SCHEMA_VERSION, check_band_record, read_band
from safety_filter.verification.algorithm import TestContext, run_paper
from safety_filter.verification.executors import resolve_executor
from safety_filter.verification.rollout import RolloutConfig
from safety_filter.verification.sampling import _values, check_value_function, derive_seed, sample_level_set
from safety_filter.verification.scenario import (
    _check_k,
    _check_unit,
    clopper_pearson_upper,
    exact_sample_count,
    run_confidence,
)

__all__ = ["BAND_SCHEMA", "BAND_SCHEMA_VERSION", "attach_band", "band_path", "band_width",
           "certify_band", "env_for", "filter_level", "load_band", "shipped_band",
           "shipped_band_for", "step_value_change", "write_band"]
#: spawn-key tag of band tests (verification: (iteration, shard) and (100, test, shard))
BAND_KEY = 300


def _record(result) -> dict:
    if isinstance(result, Mapping):
        return dict(result)
    return result.to_dict()


def step_value_change(vf, env, delta: float, samples: int = 4096, seed: int = 0,
                      dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu",
                      floor: bool | None = None) -> float:
    """The largest one-step change of ``V(., T)`` towards the boundary over one env step.

    ``samples`` states uniform on the recovered set (``{V(x, T) > delta}``, avoid) are stepped by
    the env's own integrator and step (``env.unwrapped``: ``task.dt``, ``substeps``,
    ``integrator``) with the control set's extreme points in the directions of the control box's
    corners (at most 16, the rest at random) and with the steepest-descent control
    ``u*(x, -grad V)``; returns the largest drop ``V(x) - V(x')`` (reach: the largest rise), at
    least 0. An empirical maximum, used to size the band, not part of any guarantee.

    ``floor=True`` counts a drop only down to ``delta``: ``V(x) - max(V(x'), delta)`` (reach:
    ``min(V(x'), delta) - V(x)``). That still bounds where plans start: a plan starts at ``x``
    whose look-ahead ``x'`` has ``V(x') <= delta + margin``, so ``V(x) <= delta + margin +
    drop`` with either count. It differs where one step can fall far past ``delta``, as a
    cart-pole's value does at the edge of the viable pole rates, where it falls to -26 in one
    step of 0.02 s from ``V = 0.18``: there the plain maximum is the depth of that fall, not a
    distance inside the set. ``floor=None`` (the default, as the derived margin and the band
    width use it) floors avoid filters and not reach filters: on every shipped avoid model the
    two counts agree (measured at this change); on ``rocket-landing`` the floor would move the
    derived margin from 3.685 to 3.513, so reach keeps the plain count its published filter and
    RL-suite records were made with.
    """
    from hj_envs.integrators import step_tensor  # noqa: PLC0415

    base = env.unwrapped
    system = vf.system
    if not system.same_as(base.system):
        raise ValueError("the env's system is not the value function's")
    h, substeps = base.task.dt / base.substeps, int(base.substeps)
    if floor is None:
        floor = system.mode == "avoid"
    gen = torch.Generator(device=device)
    gen.manual_seed(derive_seed(seed, 4_000_001))
    x, v, _, _ = sample_level_set(vf, int(samples), float(delta), gen, dtype, device)
    m = system.control_set.dim
    corners = list(itertools.product((-1.0, 1.0), repeat=m))
    if len(corners) > 16:
        idx = torch.randperm(len(corners), generator=torch.Generator().manual_seed(0))[:16]
        corners = [corners[int(i)] for i in idx]
    controls = [system.control_set.extreme_point(
        torch.tensor(c, dtype=dtype, device=device).expand(x.shape[0], m)) for c in corners]
    _, grad = vf.value_and_gradient(x, system.horizon)
    controls.append(system.optimal_control(x, -grad.detach()))
    worst = 0.0
    for u in controls:
        y = x
        for _ in range(substeps):
            y = step_tensor(system, y, u, h, base.integrator)
        vy = _values(vf, y, system.horizon)
        if floor:
            vy = vy.clamp(min=delta) if system.mode == "avoid" else vy.clamp(max=delta)
        dv = vy - v
        change = -dv if system.mode == "avoid" else dv
        worst = max(worst, float(change.max()))
    return worst


def band_width(vf, env, delta: float, margin: float, samples: int = 4096, seed: int = 0) -> dict:
    """``w = margin + step_value_change(...)``: ``{"width", "margin", "step_change"}``."""
    change = step_value_change(vf, env, delta, samples, seed)
    return {"width": float(margin) + change, "margin": float(margin), "step_change": change}


def certify_band(vf, result, width: float, *, epsilon: float | None = None,
                 beta: float | None = None, seed: int | None = None, robust_k: int = 0,
                 max_iterations: int = 8, rollout_config: RolloutConfig | None = None,
                 shard_size: int = 8192, executor: Any = "local",
                 device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32,
                 min_acceptance: float = 1e-4, progress: bool = False,
                 margin: float | None = None, step_change: float | None = None) -> dict:
    """The band certificate of a certified ``result`` (a :class:`VerificationResult` or a
    certificate dict) for width ``width`` (module docstring).

    ``epsilon`` and ``beta`` default to the certificate's; the rollout settings too. Returns a
    JSON-ready dict: ``width``, ``margin``, ``step_change``, ``epsilon``, ``beta``, ``samples``
    (``N_b``), ``robust_k``, ``max_iterations``, ``failures_at_delta``, ``bound_at_delta``,
    ``band_fraction_at_delta`` (the band's share of the domain, from the acceptance rate),
    ``filter_delta``, ``raised``, ``status``, ``confidence_bound``, ``history``, ``seed``,
    ``state_steps``, ``seconds`` and ``statement`` (in words).
    """
    t0 = time.perf_counter()
    check_value_function(vf)
    rec = _record(result)
    if not rec.get("certified"):
        raise ValueError("the certificate is not certified: there is no recovered set to band")
    delta = float(rec["delta"])
    if not math.isfinite(delta):
        raise ValueError(f"certified level must be finite for a band, got {delta}")
    w = float(width)
    if not (math.isfinite(w) and w > 0):
        raise ValueError(f"band width must be finite and > 0, got {width!r}")
    eps = _check_unit("epsilon", rec["epsilon"] if epsilon is None else epsilon)
    b = _check_unit("beta", rec["beta"] if beta is None else beta)
    k = _check_k(robust_k)
    M = int(max_iterations)
    if M < 1:
        raise ValueError(f"max_iterations must be >= 1, got {max_iterations}")
    config = rollout_config or RolloutConfig.from_record(rec["rollout"])
    n = exact_sample_count(eps, b, k, M)
    run_seed = derive_seed(int(rec["seed"]) if seed is None else int(seed), 4_000_000)
    run_exec, _ = resolve_executor(executor)
    ctx = TestContext(vf, run_exec, config, run_seed, int(shard_size), dtype, device, None,
                      float(min_acceptance), progress, width=w, key_prefix=(BAND_KEY,),
                      label="band")
    out = run_paper(ctx, n, k, M, level=delta)
    first = out.history[0] if out.history else None
    mode = vf.system.mode
    if first is None or not first["samples"]:  # the band at delta-hat is numerically empty
        f0, bound0, frac0 = None, None, 0.0
    else:
        f0 = int(first["failures"])
        bound0 = clopper_pearson_upper(f0, n, b)
        frac0 = float(first["acceptance_rate"])
    raised = out.converged and out.level != delta
    band = {
        "width": w, "margin": None if margin is None else float(margin),
        "step_change": None if step_change is None else float(step_change),
        "delta": delta, "epsilon": eps, "beta": b, "samples": n, "robust_k": k,
        "max_iterations": M, "failures_at_delta": f0, "bound_at_delta": bound0,
        "band_fraction_at_delta": frac0, "filter_delta": float(out.level) if out.converged
        else (float(out.history[-1]["level"]) if out.history else delta),
        "raised": bool(raised), "status": out.status,
        "confidence_bound": run_confidence(n, eps, k, M), "history": out.history,
        "seed": int(rec["seed"]) if seed is None else int(seed),
        "rollout": config.to_dict(), "state_steps": sum(h["state_steps"] for h in out.history),
        "seconds": time.perf_counter() - t0,
    }
    band["statement"] = band_statement(band, mode)
    return band


def _band_set(level: float, w: float, mode: str) -> str:
    if mode == "avoid":
        return f"{{{level:.6g} < V(x, T) <= {level + w:.6g}}}"
    return f"{{{level - w:.6g} <= V(x, T) < {level:.6g}}}"


def band_statement(band: Mapping, mode: str) -> str:
    """The band certificate in words."""
    w, d, b = band["width"], band["delta"], band["beta"]
    if band["failures_at_delta"] is None:
        return (f"Band {_band_set(d, w, mode)}: numerically empty (no band certificate); the "
                "filter keeps delta-hat.")
    s = (f"Band certificate (where the filter switches; width w={w:.4g}): {band['samples']} fresh "
         f"i.i.d. states of the band {_band_set(d, w, mode)} showed {band['failures_at_delta']} "
         f"failures, so its failing fraction is at most {band['bound_at_delta']:.3g} with "
         f"confidence 1 - {b:g} (one-sided Clopper-Pearson; the band is "
         f"{band['band_fraction_at_delta']:.3g} of the domain).")
    if band["status"] != "converged":
        return s + (f" Raising the filter's level inside the band did not converge in "
                    f"{band['max_iterations']} band tests: NO band guarantee at epsilon="
                    f"{band['epsilon']:g}; the filter uses the last tested level "
                    f"{band['filter_delta']:.6g}.")
    fd = band["filter_delta"]
    lead = (f" The band failed more often than epsilon allows, so the filter's level is raised "
            f"to {fd:.6g}: the band {_band_set(fd, w, mode)}" if band["raised"]
            else " At delta-hat the band")
    return s + (f"{lead} failed at most {band['robust_k']} times in {band['samples']} states: with "
                f"probability at least 1 - {b:g} (binomial tail, union over "
                f"{band['max_iterations']} band tests: {band['confidence_bound']:.3g}) at most "
                f"{band['epsilon']:g} of it fails; jointly with the recovered set's statement "
                f"with probability at least 1 - {2 * b:g}.")


def filter_level(certificate: Any, band: Any = None, trust: Any = "default") -> float | None:
    """The band-specific level the filter should switch at, or None (use delta-hat).

    ``band``: a band dict (the band certificate itself, the caller's own), a band record or band
    file (checked: seal and the trust policy ``trust``, :func:`load_band`), or None to take the
    certificate's own ``band`` field (a :class:`VerificationResult` or certificate dict) when it
    has one, else the shipped band file bound to the certificate (:func:`shipped_band_for`: a
    shipped model's certificate, e.g. from ``load_verified``, switches at its band's level by
    default)."""
    if band is None:
        if isinstance(certificate, (str, os.PathLike)):
            certificate = json.loads(Path(certificate).read_text())
        band = (certificate.get("band") if isinstance(certificate, Mapping)
                else getattr(certificate, "band", None))
        if not band and isinstance(certificate, Mapping):
            shipped = shipped_band_for(certificate, trust)
            band = shipped["band"] if shipped else None
    elif isinstance(band, (str, os.PathLike)):
        band = load_band(band, trust=trust)["band"]
    elif isinstance(band, Mapping) and band.get("schema") == BAND_SCHEMA:
        band = check_band_record(band, "band record", trust=trust)["band"]
    if not band:
        return None
    return float(band["filter_delta"])


# ---------------------------------------------------------------------- band files (shipped)
def band_path(certificate_path: str | os.PathLike) -> Path:
    """``<name>.band.json`` beside ``<name>.json``."""
    p = Path(certificate_path)
    return p.with_name(p.stem + ".band.json")


def shipped_band(name: str, certificate: Mapping | None = None, vf=None,
                 trust: Any = "default") -> dict | None:
    """The band file of a shipped verified model (checked, signature included; against
    ``certificate`` and ``vf`` when given, e.g. from ``load_verified(name)``), or None when there
    is none."""
    from safety_filter.trust.registry import certificate_path  # noqa: PLC0415

    p = band_path(certificate_path(name))
    return load_band(p, certificate, vf, trust) if p.is_file() else None


def shipped_band_for(certificate: Mapping, trust: Any = "default") -> dict | None:
    """The shipped band file bound to ``certificate`` (a certificate dict: the band file whose
    ``certificate_digest`` is its integrity digest, checked by :func:`load_band` under the trust
    policy ``trust``: a shipped band file must carry a trusted signature), or None."""
    from safety_filter.trust import registry  # noqa: PLC0415

    digest = (certificate.get("integrity") or {}).get("digest")
    if not digest:
        return None
    for path in sorted(Path(registry.CERTIFICATE_DIR).glob("*.band.json")):
        try:
            raw = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(raw, dict) and raw.get("certificate_digest") == digest:
            return load_band(path, certificate, trust=trust)
    return None


def write_band(path: str | os.PathLike, certificate: Mapping, band: Mapping,
               private_key: Any = None, episode: Mapping | None = None) -> dict:
    """Write a sealed band file bound to ``certificate`` (a checked certificate dict): its
    ``value_function``, ``system``, ``delta`` and integrity digest
    (:func:`safety_filter.trust.bands.band_record`), with the episode-long record ``episode``
    (:func:`safety_filter.evaluation.promise.episode_promise`) when given, signed with
    ``private_key`` (PEM path, PEM text or key object) when given. Returns the record."""
    from safety_filter.trust.bands import band_record  # noqa: PLC0415
    from safety_filter.trust.certificate import seal, write_json_atomic  # noqa: PLC0415

    sealed = seal(band_record(certificate, band, episode), private_key)
    write_json_atomic(path, sealed)
    return sealed


def load_band(path: str | os.PathLike, certificate: Mapping | None = None, vf=None,
              trust: Any = "default", public_key: Any = None) -> dict:
    """Read a band file; check its schema, seal and signature (the trust policy ``trust``,
    :mod:`safety_filter.trust.policy`, or exactly ``public_key`` when given) and, when given, its
    binding to ``certificate`` (digest and delta) and to ``vf``
    (:func:`safety_filter.trust.bands.read_band`). ``ValueError`` naming the problem."""
    return read_band(path, certificate, vf, trust, public_key)


def env_for(system):
    """A registered env of ``system`` (the first preset whose system is the same), or None."""
    import gymnasium as gym  # noqa: PLC0415

    from hj_envs.envs import ENV_PRESETS, register_envs  # noqa: PLC0415
    from hj_envs.systems import make_system  # noqa: PLC0415

    register_envs()
    for system_name, _, env_id in ENV_PRESETS.values():
        try:
            if make_system(system_name).same_as(system):
                return gym.make(env_id)
        except (TypeError, ValueError):
            continue
    return None


def attach_band(result, vf, margin: float = 0.02, width: float | None = None, env=None,
                **kwargs) -> dict:
    """Certify the band of a certified ``result`` and store it as ``result.band`` (so the
    certificate written next carries it); returns the band dict.

    ``width`` defaults to ``margin + step_value_change`` over one step of ``env`` (default: the
    registered env of ``vf.system``; ``ValueError`` when there is none: give ``width``).
    ``kwargs`` go to :func:`certify_band` (``epsilon``, ``beta``, ``executor``, ...)."""
    if not result.certified:
        raise ValueError("the verification did not certify a level: there is no band")
    change = None
    if width is None:
        env = env if env is not None else env_for(vf.system)
        if env is None:
            raise ValueError(f"no registered env for {vf.system.spec()}: give the band width")
        change = step_value_change(vf, env, result.delta)
        width = float(margin) + change
    band = certify_band(vf, result, width, margin=margin, step_change=change, **kwargs)
    result.band = band
    return band
