"""Checkpoint of a running validation, so that a 1M-sample validation can be split into pieces.

:func:`safety_filter.verification.validate.validate` draws its samples in chunks from one seeded
generator. After each chunk it may write this checkpoint: the run's identity (``header``: the
value function's fingerprint, system, level, sample counts, seed, chunk, rollout settings,
dtype and device), the phase (``"set"``, the recovered-set estimate, then ``"domain"``), the
counters so far, the generator's state and the seconds spent. A rerun with the same header
restores all of it and goes on from the next chunk, so a resumed validation gives exactly the
figures of an uninterrupted one; a checkpoint of another run is refused. The file is replaced
atomically, so an interruption mid-write leaves the previous checkpoint.
"""

from __future__ import annotations

import base64
import json
from pathlib import Path

import torch

from hj_envs.fileio import atomic_write_json

__all__ = ["ValidationJournal"]

SCHEMA = "hjr-validation-journal"


class ValidationJournal:
    """A validation's checkpoint file (module docstring); ``state`` is None for a fresh run."""

    def __init__(self, path, header: dict):
        self.path = Path(path)
        self.header = json.loads(json.dumps(header))
        self.state: dict | None = None
        if self.path.exists() and self.path.stat().st_size > 0:
            rec = json.loads(self.path.read_text())
            if rec.get("schema") != SCHEMA:
                raise ValueError(f"{self.path} is not a validation journal")
            if rec.get("header") != self.header:
                raise ValueError(f"validation journal {self.path} belongs to another run: "
                                 f"{rec.get('header')}")
            self.state = rec["state"]

    def restore(self, gen: torch.Generator) -> dict | None:
        """Put the saved generator state into ``gen``; return the saved counters (or None)."""
        if self.state is None:
            return None
        raw = base64.b64decode(self.state["generator"])
        gen.set_state(torch.frombuffer(bytearray(raw), dtype=torch.uint8))
        return {k: v for k, v in self.state.items() if k != "generator"}

    def save(self, gen: torch.Generator, counters: dict) -> None:
        """Record ``counters`` (the run's progress, JSON-ready) and ``gen``'s state."""
        raw = gen.get_state().numpy().tobytes()
        self.state = {**counters, "generator": base64.b64encode(raw).decode("ascii")}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(self.path, {"schema": SCHEMA, "schema_version": 1,
                                      "header": self.header, "state": self.state})
