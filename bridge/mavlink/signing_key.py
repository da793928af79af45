"""The MAVLink 2 signing key, as every command takes it: `--signing-key HEX` or
`--signing-key-file PATH`.

A key on the command line shows in `ps` and shell histories; a file (mode 0600, as PX4's
`mavlink signing` keys are kept) does not. The file holds the 64 hex digits (whitespace and a
trailing newline are ignored) or the 32 raw bytes. No message here or anywhere else ever
contains the key itself.
"""

from __future__ import annotations

import argparse
from pathlib import Path

KEY_BYTES = 32


def add_arguments(p: argparse.ArgumentParser, what: str = "MAVLink 2 signing key") -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--signing-key", default=None, metavar="HEX", help=f"{what} (64 hex digits)")
    g.add_argument("--signing-key-file", default=None, type=Path, metavar="PATH",
                   help=f"{what} from a file (64 hex digits or 32 raw bytes; never printed)")


def from_arguments(a: argparse.Namespace) -> bytes | None:
    """The key the flags give (None: no signing); ValueError that never quotes the key."""
    if a.signing_key is not None:
        return parse_hex(a.signing_key, "--signing-key")
    if a.signing_key_file is not None:
        return read_file(a.signing_key_file)
    return None


def parse_hex(text: str, where: str) -> bytes:
    try:
        key = bytes.fromhex(text.strip())
    except ValueError:
        key = b""
    if len(key) != KEY_BYTES:
        raise ValueError(f"{where} must be 64 hex digits ({KEY_BYTES} bytes)")
    return key


def read_file(path: Path) -> bytes:
    try:
        raw = Path(path).read_bytes()
    except OSError as e:
        raise ValueError(f"--signing-key-file {path}: cannot read it ({e.strerror})") from None
    if len(raw) == KEY_BYTES:
        return raw
    try:
        return parse_hex(raw.decode("ascii"), f"--signing-key-file {path}")
    except UnicodeDecodeError:
        raise ValueError(f"--signing-key-file {path} must hold 64 hex digits or {KEY_BYTES} raw bytes") from None
