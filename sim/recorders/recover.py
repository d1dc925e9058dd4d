"""Rewrite recordings a hard kill (SIGKILL, power loss) left without their footer into valid, indexed files.

A killed patrol leaves both files readable up to the last flushed chunk, but without the
footer and summary that seeking readers need: mcap's `make_reader` (what most tools use)
raises, and `rerun rrd verify` fails. This reads each file front to back, keeps every
complete record, and writes `<name>.recovered.<ext>` beside it (or replaces it with
`--in-place`, through a temporary file, so the original survives any failure).

    python -m sim.recorders.recover recordings/patrol-...-180s.mcap recordings/patrol-...-180s.rrd
    python -m sim.recorders.recover --in-place recordings/*.mcap

MCAP is rewritten with the `mcap` library's stream reader and writer (schemas, channels,
messages with their times and sequence numbers, metadata, attachments); `.rrd` with the
`rerun` command line that `rerun-sdk` installs (`rerun rrd merge --continue-on-error`).
"""

from __future__ import annotations

import argparse
import struct
import subprocess
import sys
from pathlib import Path

from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from sim.recorders.readback import rerun_cli
from sim.version import add_version_flag


try:
    from zstandard import ZstdError as zstd_error
except ImportError:  # pragma: no cover (mcap's zstd support pulls zstandard in)
    zstd_error = McapError


def recovered_path(path: Path) -> Path:
    """`<name>.recovered.<ext>` beside `path`."""
    return path.with_name(f"{path.stem}.recovered{path.suffix}")


def recover_mcap(src: Path, dst: Path) -> int:
    """Copy every complete record of `src` into a new indexed MCAP `dst`; returns the messages kept."""
    kept = 0
    with open(src, "rb") as fin, open(dst, "wb") as fout:
        writer = Writer(fout, compression=CompressionType.ZSTD)
        writer.start(profile="", library="relaynet recover")
        schemas: dict[int, int] = {}  # id in src -> id in dst
        channels: dict[int, int] = {}
        try:
            for record in StreamReader(fin, emit_chunks=False).records:
                if isinstance(record, Schema):
                    schemas[record.id] = writer.register_schema(record.name, record.encoding, record.data)
                elif isinstance(record, Channel):
                    channels[record.id] = writer.register_channel(
                        record.topic, record.message_encoding, schemas.get(record.schema_id, 0), dict(record.metadata))
                elif isinstance(record, Message) and record.channel_id in channels:
                    writer.add_message(channels[record.channel_id], record.log_time, record.data,
                                       record.publish_time, record.sequence)
                    kept += 1
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, dict(record.metadata))
                elif isinstance(record, Attachment):
                    writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type,
                                          record.data)
        except (McapError, EOFError, ValueError, struct.error, zstd_error):
            pass  # a torn tail: keep every complete record before it
        writer.finish()
    return kept


def recover_rrd(src: Path, dst: Path) -> None:
    """Rewrite `src` into `dst` with rerun's own merge (which writes the footer)."""
    proc = subprocess.run([rerun_cli(), "rrd", "merge", "--continue-on-error", str(src), "-o", str(dst)],
                          capture_output=True, text=True)
    if proc.returncode != 0 or not dst.exists():
        last = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        raise RuntimeError(f"rerun rrd merge failed on {src}: {last[0]}")


def recover(path: Path, in_place: bool = False) -> Path:
    """Recover one `.mcap` or `.rrd`; returns the file written. One-line errors for bad paths."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such recording")
    if path.suffix not in (".mcap", ".rrd"):
        raise ValueError(f"{path}: not a .mcap or .rrd recording")
    out = path.with_name(f".{path.name}.recovering") if in_place else recovered_path(path)
    try:
        if path.suffix == ".mcap":
            recover_mcap(path, out)
        else:
            recover_rrd(path, out)
    except BaseException:
        out.unlink(missing_ok=True)
        raise
    if in_place:
        out.replace(path)
        return path
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim.recorders.recover", description=__doc__.split("\n\n")[0])
    add_version_flag(ap)
    ap.add_argument("files", nargs="+", type=Path, help=".mcap and .rrd recordings")
    ap.add_argument("--in-place", action="store_true", help="replace each file (through a temporary file)")
    args = ap.parse_args(argv)
    status = 0
    for path in args.files:
        try:
            print(f"{path} -> {recover(path, args.in_place)}")
        except (OSError, ValueError, RuntimeError) as exc:
            print(f"sim.recorders.recover: error: {exc}", file=sys.stderr)
            status = 1
    return status


if __name__ == "__main__":
    sys.exit(main())
