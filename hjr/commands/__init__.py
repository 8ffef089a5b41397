"""The subcommands of ``hjr``: one module each, imported only when its command runs.

:data:`COMMANDS` names every command, the module that defines it and its one-line help, so that
``hjr --help`` lists them all without importing any (a command's flags may need torch: ``hjr
train`` has one per :class:`~training.config.TrainConfig` field). A module's ``register(sub)``
adds its commands with :func:`add_command`, which takes the help from the table and refuses
abbreviated options (``--step`` is not read as ``--steps``). :func:`add_progress_arguments` gives
every long-running command the same ``--no-progress`` and ``--quiet``.
"""

from __future__ import annotations

import argparse

__all__ = ["COMMANDS", "add_command", "add_progress_arguments"]

#: command name -> (defining module, one-line help), in ``hjr --help`` order
COMMANDS: dict[str, tuple[str, str]] = {
    "list": ("hjr.commands.listing",
             "list systems, their parameters, env ids and shipped models"),
    "train": ("hjr.commands.train", "train a DeepReach value function"),
    "import-reference": ("hjr.commands.train",
                         "convert a published DeepReach reference network to safetensors+JSON"),
    "verify": ("hjr.commands.verify", "scenario-optimisation verification, writes a certificate"),
    "refine": ("hjr.commands.refine", "verification-guided refinement of a value network"),
    "audit": ("hjr.commands.audit", "check a certificate and re-run the verification it records"),
    "keygen": ("hjr.commands.keys", "make an Ed25519 key pair for signing certificates"),
    "sign": ("hjr.commands.keys", "sign an intact certificate with an Ed25519 private key"),
    "ground-truth": ("hjr.commands.ground_truth",
                     "solve a <= 4-D system's BRT on a grid (hj_reachability)"),
    "plot": ("hjr.commands.ground_truth", "the paper's figures as PNG"),
    "demo": ("hjr.commands.demo",
             "an agent with and without the safety filter (shipped verified model)"),
    "rl": ("hjr.commands.rl", "train an SB3 agent with/without the safety filter; count failures"),
    "bench": ("hjr.commands.bench",
              "a small run of the RL suite: every arm on one env, one algorithm, one seed"),
}


def add_command(sub: argparse._SubParsersAction, name: str, **kwargs) -> argparse.ArgumentParser:
    """The parser of command ``name`` (its help from :data:`COMMANDS`, no abbreviated options)."""
    return sub.add_parser(name, help=COMMANDS[name][1], allow_abbrev=False, **kwargs)


def add_progress_arguments(parser: argparse.ArgumentParser) -> None:
    """``--progress/--no-progress`` (progress bars on stderr, default on) and ``--quiet``.

    ``--quiet`` means no progress bars and nothing on stdout: only warnings and errors (stderr);
    the exit status and the files written carry the result (:func:`hjr.main.main` applies it).
    """
    parser.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True,
                        help="progress bars on stderr (default on; --no-progress keeps the report)")
    parser.add_argument("--quiet", action="store_true",
                        help="no progress bars and no report on stdout: only warnings and errors "
                             "(the exit status and the files written carry the result)")
