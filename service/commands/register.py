"""``posebank register MESH --name N``: upload a mesh to a running service (admin token needed)."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import httpx

from service.commands._client import add_url_argument, print_json, report_error

_FINAL = ("ready", "failed", "stale")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("mesh", type=Path, help="mesh file (.ply .obj .stl .glb .gltf)")
    parser.add_argument("--name", required=True, help="object name")
    parser.add_argument("--units", choices=("mm", "cm", "m"), help="mesh units (default: inferred)")
    parser.add_argument("--views", help="viewpoint set, e.g. upper-2 or full-2 (default: the server's)")
    parser.add_argument("--inplane-step-deg", type=float, help="in-plane step; 360 = none")
    parser.add_argument("--token", default=os.environ.get("POSEBANK_ADMIN_TOKEN"),
                        help="admin token (default: POSEBANK_ADMIN_TOKEN)")
    parser.add_argument("--wait", action="store_true", help="poll until the object is ready or failed")
    parser.add_argument("--wait-timeout", type=float, default=1800.0, help="seconds to wait with --wait")
    add_url_argument(parser)


def main(args: argparse.Namespace) -> int:
    if not args.mesh.is_file():
        print(f"no such file: {args.mesh}", file=sys.stderr)
        return 2
    headers = {"Authorization": f"Bearer {args.token}"} if args.token else {}
    fields = {"name": args.name}
    for key in ("units", "views", "inplane_step_deg"):
        if getattr(args, key) is not None:
            fields[key] = str(getattr(args, key))
    with httpx.Client(base_url=args.url, headers=headers, timeout=args.timeout) as client:
        with args.mesh.open("rb") as handle:
            response = client.post("/objects", data=fields, files={"mesh": (args.mesh.name, handle)})
        if response.status_code != 202:
            return report_error(response)
        created = response.json()
        if not args.wait:
            print_json(created)
            return 0
        deadline = time.monotonic() + args.wait_timeout
        while True:
            response = client.get(f"/objects/{created['id']}")
            if response.status_code != 200:
                return report_error(response)
            info = response.json()
            if info["status"] in _FINAL or time.monotonic() > deadline:
                break
            print(f"{info['status']} {info['progress']:.0%}", file=sys.stderr)
            time.sleep(1.0)
        print_json(info)
        return 0 if info["status"] == "ready" else 1
