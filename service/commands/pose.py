"""``posebank pose IMAGE [--bbox x,y,w,h] [--K ...]``: ask a running service for the pose."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import httpx

from service.commands._client import add_url_argument, print_json, report_error


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("image", type=Path, help="PNG or JPEG: a crop, or a full image with --bbox")
    parser.add_argument("--bbox", help="x,y,w,h of the object in IMAGE, pixels")
    parser.add_argument("--K", dest="K", help="intrinsics, 9 numbers row-major (comma separated or JSON)")
    parser.add_argument("--mask", type=Path, help="PNG mask of IMAGE's size")
    parser.add_argument("--object-ids", help="comma list of object ids to consider")
    parser.add_argument("--top-k", type=int, default=1)
    parser.add_argument("--min-confidence", help="0-1; below it the answer is null (default: the server's)")
    parser.add_argument("--api-key", default=os.environ.get("POSEBANK_API_KEY"),
                        help="X-API-Key (default: POSEBANK_API_KEY)")
    add_url_argument(parser)


def main(args: argparse.Namespace) -> int:
    for path in (args.image, args.mask):
        if path is not None and not path.is_file():
            print(f"no such file: {path}", file=sys.stderr)
            return 2
    fields = {"top_k": str(args.top_k)}
    for key in ("bbox", "K", "object_ids", "min_confidence"):
        if getattr(args, key) is not None:
            fields[key] = getattr(args, key)
    files = {"image": (args.image.name, args.image.read_bytes())}
    if args.mask is not None:
        files["mask"] = (args.mask.name, args.mask.read_bytes())
    headers = {"X-API-Key": args.api_key} if args.api_key else {}
    with httpx.Client(base_url=args.url, headers=headers, timeout=args.timeout) as client:
        response = client.post("/pose", data=fields, files=files)
    if response.status_code != 200:
        return report_error(response)
    print_json(response.json())
    return 0
