"""``nsres router``: its options, and the zenoh config they give ``services.router.main.main``."""

from __future__ import annotations

import argparse

__all__ = ["configure", "run"]


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of nsres router: the shared zenoh options only."""


def run(args: argparse.Namespace) -> int:
    """Route until SIGINT or SIGTERM."""
    from services.router.main import RouterSettings, main, router_config

    conf, endpoints = router_config(args)
    return main(conf, RouterSettings(endpoints))
