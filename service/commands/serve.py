"""``posebank serve``: run the REST service with uvicorn (settings from POSEBANK_* env vars; flags win)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", help="bind address (default: POSEBANK_HOST or 127.0.0.1)")
    parser.add_argument("--port", type=int, help="port (default: POSEBANK_PORT or 8000)")
    parser.add_argument("--data-dir", type=Path, help="objects, banks and the database (default ./data)")
    parser.add_argument("--model", type=Path, help="feature model directory (default models/default)")
    parser.add_argument("--log-level", help="uvicorn/posebank log level (default INFO)")


def main(args: argparse.Namespace) -> int:
    import sys

    import uvicorn
    from pydantic import ValidationError

    from service.app import create_app
    from service.config import Settings

    overrides = {key: value for key, value in (("host", args.host), ("port", args.port),
                                               ("data_dir", args.data_dir), ("model", args.model),
                                               ("log_level", args.log_level)) if value is not None}
    try:
        settings = Settings(**overrides)
    except ValidationError as exc:  # a setting, or a combination of them, that makes no sense: say which
        problems = "; ".join(f"{'.'.join(map(str, error['loc'])) or 'settings'}: {error['msg']}"
                             for error in exc.errors())
        print(f"posebank serve: invalid settings: {problems}", file=sys.stderr)
        return 2
    app = create_app(settings)
    # One process: the model, the banks and the build worker live in it (workers would duplicate them).
    uvicorn.run(app, host=settings.host, port=settings.port, log_level=settings.log_level.lower(),
                timeout_graceful_shutdown=10)
    return 0
