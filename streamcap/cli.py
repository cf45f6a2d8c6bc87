"""The `streamcap` command line."""

from __future__ import annotations

import argparse
import sys

from streamcap import __version__


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="streamcap",
        description="Streaming multi-person full-body (SMPL-X) markerless motion capture.",
    )
    parser.add_argument("--version", action="version", version=f"streamcap {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.add_parser("demo", help="run the built-in synthetic scene end to end (no files needed)")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    if args.command == "demo":
        print("streamcap demo: the engine is not built yet")
        return 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
