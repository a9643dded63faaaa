"""``posebank openapi [--check]``: write ``openapi.yaml`` (the repository root) from the app, or exit 1 if the
file differs from what the app serves (the test suite runs the check)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from service.config import REPO_ROOT

OPENAPI_PATH = REPO_ROOT / "openapi.yaml"


def render_openapi() -> str:
    """The app's OpenAPI document as YAML. Settings only shape limits, never the schema; fixed values keep
    the document independent of environment variables."""
    import yaml

    from service.app import create_app
    from service.config import Settings

    app = create_app(Settings(_env_file=None, data_dir=Path("unused"), admin_token=None, api_key=None))
    return yaml.safe_dump(app.openapi(), sort_keys=False, allow_unicode=True, width=100)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--check", action="store_true", help="exit 1 if the file differs from the app's schema")
    parser.add_argument("--out", type=Path, default=OPENAPI_PATH, help="the file (default: openapi.yaml)")


def main(args: argparse.Namespace) -> int:
    text = render_openapi()
    if args.check:
        current = args.out.read_text() if args.out.exists() else ""
        if current != text:
            print(f"{args.out} is out of date; run: posebank openapi", file=sys.stderr)
            return 1
        print(f"{args.out} is up to date")
        return 0
    args.out.write_text(text)
    print(f"wrote {args.out}")
    return 0
