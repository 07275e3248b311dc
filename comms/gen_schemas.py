"""Write or check the message JSON Schema files: `python -m comms.gen_schemas [--write]`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from comms.schema import SCHEMA_DIR, stale_schemas, write_schemas


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m comms.gen_schemas", description="Write or check the message JSON Schemas."
    )
    parser.add_argument("--write", action="store_true", help="rewrite comms/schemas/*.json")
    parser.add_argument("--dir", type=Path, default=SCHEMA_DIR, help="schema directory")
    args = parser.parse_args(argv)
    if args.write:
        for path in write_schemas(args.dir):
            print(path)
        return 0
    stale = stale_schemas(args.dir)
    for path in stale:
        print(f"stale: {path}", file=sys.stderr)
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main())
