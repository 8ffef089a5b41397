"""Shard journal: an append-only JSONL record of finished shards, so that an interrupted
verification resumes where it stopped and gives exactly the uninterrupted result."""

from __future__ import annotations

import json
from pathlib import Path

from safety_filter.verification.shards import ShardOutcome, ShardTask, run_shard

__all__ = ["Journal", "journaled"]


class Journal:
    """Append-only JSONL record of finished shards, so an interrupted run resumes where it stopped.

    The first line identifies the run (value-function fingerprint, system, seed, N, shard size,
    rollout settings, k, M, and the method's own settings); a journal of another run is refused.
    Each further line is one :class:`ShardOutcome` with its task's level. Shards are deterministic
    in their seeds, so a resumed run gives exactly the result of an uninterrupted one.
    """

    def __init__(self, path, header: dict):
        self.path, self.header, self.done = Path(path), header, {}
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
            fh.write(json.dumps(rec) + "\n")
            fh.flush()


def journaled(executor, journal: Journal | None):
    """``executor`` with finished shards read from / recorded in ``journal`` (None: unchanged)."""
    from safety_filter.verification.executors import local_executor  # noqa: PLC0415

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
