"""Command-line interface, one module per command:

* ``jaxnav simulate`` (:mod:`jaxnav.cli.simulate`): Monte Carlo studies of simulated presets;
* ``jaxnav tune`` (:mod:`jaxnav.cli.tune`): gradient-based noise tuning through the whole filter;
* ``jaxnav run`` (:mod:`jaxnav.cli.run`): real data (:mod:`jaxnav.episodes.real`, :mod:`jaxnav.evaluate`);
* ``jaxnav batch`` (:mod:`jaxnav.cli.batch`): many sequences of a manifest (:mod:`jaxnav.batch_manifest`).

The CLI turns on float64 (the library itself never does).
"""

from __future__ import annotations

import argparse

_DESCRIPTION = (
    "Landmark-free vision-aided inertial navigation: simulate and study presets, tune the noise model "
    "through the filter, run real datasets, filter manifests of many sequences (float64 throughout)."
)


def build_parser() -> argparse.ArgumentParser:
    """The ``jaxnav`` parser with every command's sub-parser."""
    from jaxnav.cli import batch, run, simulate, tune

    p = argparse.ArgumentParser(prog="jaxnav", description=_DESCRIPTION)
    sub = p.add_subparsers(dest="command", required=True)
    for module in (simulate, tune, run, batch):
        module.add_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` (default: the command line) and run the command; its exit code."""
    args = build_parser().parse_args(argv)
    return int(args.func(args))


__all__ = ["build_parser", "main"]
