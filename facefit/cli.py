"""``facefit`` command line.

Each part of the project registers its own sub-commands (``register(subparsers)``), imported
lazily so that, say, ``facefit model info`` never imports the web framework; a later part may extend
an earlier one's (``facefit.client`` adds ``--server`` to ``fit``).
"""

from __future__ import annotations

import argparse
import importlib
import sys

#: (module, sub-commands it registers); the module has ``register(subparsers)``.
COMMAND_MODULES = [
    ("engine.model._cli", ["model"]),
    ("engine.cli", ["fit", "bench"]),
    ("facefit.client", ["fit"]),        # adds --server URL to engine.cli's fit: the same fit on a service
    ("service.cli", ["serve"]),
    ("worker.cli", ["worker"]),
]


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="facefit", description="3D face fitting with a morphable model")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module_name, commands in COMMAND_MODULES:
        if only is not None and only not in commands:
            continue
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name and (exc.name == module_name or module_name.startswith(exc.name + ".")):
                continue  # that part of the project is not there (yet)
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    first = next((a for a in argv if not a.startswith("-")), None)
    known = {c for _, cs in COMMAND_MODULES for c in cs}
    parser = build_parser(first if first in known else None)
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
