"""The ``posebank`` console script. Each subcommand is a module with ``add_arguments(parser)`` and
``main(args) -> int``; modules load lazily so ``posebank serve`` never imports torch."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "serve": ("service.commands.serve", "run the REST service"),
    "render": ("service.commands.render", "render templates of a mesh to PNGs + templates.json"),
    "register": ("service.commands.register", "register a mesh with a running service"),
    "pose": ("service.commands.pose", "ask a running service for the pose in an image"),
    "openapi": ("service.commands.openapi", "write openapi.yaml from the app (--check: fail if it drifted)"),
    "export": ("model_export.export", "export a backbone + aggregator to ONNX (needs the export extra)"),
    "params": ("model_export.params", "print aggregator parameter counts (needs the export extra)"),
    "train": ("model_export.train", "train an aggregator on synthetic renders (needs the train extra)"),
    "eval": ("model_export.evaluate", "evaluate a model on a BOP dataset"),
    "quantize": ("model_export.quantize", "an int8 copy of a model's backbone graph (needs the export extra)"),
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="posebank", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        cmd = sub.add_parser(name, help=help_text, description=help_text)
        if only is None or only == name:
            module = importlib.import_module(module_name)
            module.add_arguments(cmd)
            cmd.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    chosen = next((a for a in argv if a in COMMANDS), None)
    if chosen is None:
        build_parser(only="-").parse_args(argv)  # prints usage / errors
        return 2
    try:
        parser = build_parser(only=chosen)
    except ModuleNotFoundError as exc:
        print(f"posebank {chosen}: missing dependency {exc.name!r}; install the extra it needs "
              f"(pip install -e '.[export]' or '.[train]')", file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
    return int(args._module.main(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
