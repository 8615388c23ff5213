"""The ``dwtbem`` command: ``dwtbem demo`` (the main job) and ``dwtbem bench``."""

from __future__ import annotations

import argparse
import sys


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dwtbem",
        description="Wavelet + boundary-element shape servoing of soft tissue (DWT-BEM).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    demo = sub.add_parser(
        "demo",
        help="run the main job on embedded defaults (liver, contour feedback, 3 PSMs)",
        description="Closed-loop contour servoing of the default liver model.",
    )
    demo.add_argument("--out", default="dwtbem_demo", help="output folder (default: %(default)s)")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``dwtbem`` console script; returns the exit status."""
    parser = _build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    if args.command == "demo":
        print("dwtbem demo: the closed loop is not built yet (see the project's open issues).",
              file=sys.stderr)
        return 2
    parser.error(f"unknown command {args.command!r}")
    return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
