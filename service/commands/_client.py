"""Shared bits of the HTTP client commands (register, pose)."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys

import httpx

DEFAULT_URL = "http://127.0.0.1:8000"
# httpx logs every request at INFO (the CLI's level); stdout must stay pure JSON and stderr readable.
logging.getLogger("httpx").setLevel(logging.WARNING)


def add_url_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--url", default=os.environ.get("POSEBANK_URL", DEFAULT_URL),
                        help=f"service base URL (default: POSEBANK_URL or {DEFAULT_URL})")
    parser.add_argument("--timeout", type=float, default=60.0, help="seconds per HTTP request")


def report_error(response: httpx.Response) -> int:
    try:
        error = response.json()["error"]
        print(f"error {response.status_code} {error['code']}: {error['message']}", file=sys.stderr)
    except (ValueError, KeyError, TypeError):
        print(f"error {response.status_code}: {response.text[:500]}", file=sys.stderr)
    return 1


def print_json(body: object) -> None:
    json.dump(body, sys.stdout, indent=2)
    sys.stdout.write("\n")
