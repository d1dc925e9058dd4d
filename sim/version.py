"""The installed distribution's version, and the `--version` flag every command line shows."""

from __future__ import annotations

import argparse
from importlib.metadata import PackageNotFoundError, version

try:
    VERSION = version("relaynet")
except PackageNotFoundError:  # a bare checkout on sys.path, never installed
    VERSION = "0+unknown"


def add_version_flag(parser: argparse.ArgumentParser) -> None:
    """`--version`: print `<prog> <version>` and exit 0."""
    parser.add_argument("--version", action="version", version=f"%(prog)s {VERSION} (relaynet)")
