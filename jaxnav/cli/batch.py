"""``jaxnav batch``: filter every sequence of a manifest, resumable, sharded over the devices
or spread over worker processes (:mod:`jaxnav.batch_manifest`)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from jaxnav.cli.common import add_cache_argument, configure_jax, say


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``batch MANIFEST --out DIR`` to the ``jaxnav`` sub-commands."""
    b = subparsers.add_parser("batch", help="filter every sequence of a manifest (resumable), sharded over all devices")
    b.add_argument("manifest", help="manifest JSON file, or a folder (its manifest.json, else every *.json)")
    b.add_argument("--out", required=True, help="output folder; sequences already reported there are skipped")
    b.add_argument("--batch-size", type=int, default=None, help="sequences per sharded call (default: devices)")
    b.add_argument("--devices", type=int, default=None,
                   help="CPU host devices (default: every core; only before JAX has started)")  # fmt: skip
    b.add_argument("--workers", type=int, default=None,
                   help="N worker processes of one device each (0: devices; default: one per core on a "
                        "CPU-only machine, where workers were faster, else devices)")  # fmt: skip
    add_cache_argument(b)
    b.set_defaults(func=cmd_batch)
    return b


def cmd_batch(args: argparse.Namespace) -> int:
    """Run ``jaxnav batch``; returns the exit code."""
    from jaxnav.batch import configure_host_devices  # before JAX starts: it sets the host devices

    configure_host_devices(getattr(args, "devices", None))
    import jax

    from jaxnav.batch_manifest import load_sequence, read_manifest, registered_datasets, run_manifest

    configure_jax(args)
    if args.batch_size is not None and args.batch_size < 1:
        raise SystemExit("jaxnav: --batch-size must be at least 1")
    workers = getattr(args, "workers", None)
    if workers is None:  # the faster of the two on CPU (module docstring), devices elsewhere
        cores = os.cpu_count() or 1
        workers = cores if cores > 1 and jax.default_backend() == "cpu" else 0
    if workers < 0:
        raise SystemExit("jaxnav: --workers must be 0 (devices) or more")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise SystemExit(f"jaxnav: --out {out} exists and is not a folder")
    try:
        entries = read_manifest(args.manifest)
        for e in entries:  # fail on unsupported entries before anything runs
            if "dataset" in e and e["dataset"] not in registered_datasets():
                load_sequence(e)
        run_manifest(entries, out, batch_size=args.batch_size, workers=workers, progress=say)
    except (ValueError, TypeError) as e:
        raise SystemExit(f"jaxnav: {e}") from None
    sys.stdout.flush()
    return 0
