"""The ``dwam`` subcommands that live in ``training`` (the ``dwam.commands`` entry point): light to
import, so that every ``dwam`` call can register them; the work is imported when one runs."""

from __future__ import annotations

import argparse

from .sim.env import SCENARIOS


def drive_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--url", default="http://127.0.0.1:8000", help="a running dwam server")
    p.add_argument("--api-key", default=None)
    p.add_argument("--scenario", default="highway-dense", choices=sorted(SCENARIOS))
    p.add_argument("--seed", type=int, default=0, help="highway-env's episode seed")
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--rounds", type=int, default=3, help="the plans' editing rounds")
    p.add_argument("--out", default="drive.gif", help="animated GIF of the camera with each plan")
    p.add_argument("--summary", default=None, help="also write the summary as JSON here")


def drive(args) -> int:
    from .drive import run  # torch, highway-env and tqdm only when a drive runs

    return run(args)


def register(sub, handlers: dict) -> None:
    """Add the subcommands to ``dwam``'s parser and their handlers to ``handlers``."""
    drive_arguments(sub.add_parser("drive", help="drive highway-env closed loop through a running server"))
    handlers["drive"] = drive
