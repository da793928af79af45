"""The benchmarks' runner: `python -m benchmarks NAME [flags]` runs benchmark NAME with its flags.

    .venv/bin/python -m benchmarks --list              # each benchmark and what it measures
    .venv/bin/python -m benchmarks NAME --help         # its flags
    .venv/bin/python -m benchmarks NAME [flags]        # the same as python -m benchmarks.NAME [flags]

NAME is a module of this folder (BENCHMARKS); the others are what they share (HELPERS). Every
benchmark prints the host reference first and takes --csv PATH (benchmarks/common.py). An
unknown NAME exits with status 2.
"""

from __future__ import annotations

import ast
import importlib
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent

BENCHMARKS = (     # make bench's, in its order, then the ones it leaves out
    "sitl_speed", "sim_speed", "sim_scaling", "loss_errors", "fly_latency", "fly_scaling", "fly_receive",
    "fly_tick", "mavlink_codec", "spaced_frames", "conditions", "fly_vs_sim", "lossy_links", "recording_cost",
    "soak", "compare_runs", "host_speed", "outside_clients", "px4_hover", "px4_vs_sitl", "fly_connect",
)
HELPERS = {
    "common": "flags, host reference, tables and CSV, SITL fleets, report figures",
    "sitl_flight": "one `mlcs fly` flight against `mlcs sitl` (or any fleet), within a time budget",
}


def describe(name: str) -> str:
    """The first line of a benchmark's docstring, read without importing it."""
    doc = ast.get_docstring(ast.parse((HERE / f"{name}.py").read_text(encoding="utf-8"))) or ""
    return doc.strip().splitlines()[0] if doc.strip() else ""


def listing() -> str:
    width = max(map(len, BENCHMARKS))
    return "\n".join(f"{name:<{width}}  {describe(name)}" for name in BENCHMARKS)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__.strip() + "\n\n" + listing(), file=sys.stdout if argv else sys.stderr)
        return 0 if argv else 2
    if argv[0] == "--list":
        print(listing())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in BENCHMARKS:
        print(f"python -m benchmarks: unknown benchmark {name!r}; `python -m benchmarks --list` lists them "
              f"({', '.join(BENCHMARKS)})", file=sys.stderr)
        return 2
    module = importlib.import_module(f"benchmarks.{name}")
    return module.main(rest)


if __name__ == "__main__":
    raise SystemExit(main())
