"""Write ``openapi.yaml`` (repository root) from the app; ``--check`` exits 1 if the file has drifted.

    .venv/bin/python scripts/gen_openapi.py           # regenerate
    .venv/bin/python scripts/gen_openapi.py --check   # CI / tests
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import yaml

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))
OPENAPI_PATH = REPO_ROOT / "openapi.yaml"


def render_openapi() -> str:
    from service.app import create_app
    from service.config import Settings

    # Settings only shape limits, never the schema; fixed values keep the document independent of env vars.
    app = create_app(Settings(_env_file=None, data_dir=Path("unused"), admin_token=None, api_key=None))
    return yaml.safe_dump(app.openapi(), sort_keys=False, allow_unicode=True, width=100)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="fail if openapi.yaml differs from the app")
    args = parser.parse_args(argv)
    text = render_openapi()
    if args.check:
        current = OPENAPI_PATH.read_text() if OPENAPI_PATH.exists() else ""
        if current != text:
            print(f"{OPENAPI_PATH} is out of date; run: python scripts/gen_openapi.py", file=sys.stderr)
            return 1
        print(f"{OPENAPI_PATH} is up to date")
        return 0
    OPENAPI_PATH.write_text(text)
    print(f"wrote {OPENAPI_PATH}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
