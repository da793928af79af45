"""What every benchmark shares: its flags, the host reference, its tables, the SITL fleets it
starts and the report.json figures it reads.

A benchmark builds its argument parser with `parser(__file__, __doc__)` and, once parsed, runs
inside `with start(args) as run:`, which prints the host reference first (benchmarks.host_speed:
the CPU time of a fixed Python workload on this machine, ms; the same code costs more CPU when it
is slower) and again at the end. Its tables are `Table`s, printed with `run.show(table)` as
Markdown; a table made with `live=True` also prints each row to stderr as it is added (the
progress of a long benchmark).

CSV: every benchmark takes `--csv PATH`. With it, `run.show` also writes each table it prints as
CSV (UTF-8, a header row, then one row per table row, each cell as printed): the run's first
table to PATH, each further one beside it, its name added to PATH's stem (`sim_speed --csv
out.csv` writes out.csv, the tick's cost, and out-missions.csv). Without `--csv` nothing is
written. `read_csv` reads such a file back.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from benchmarks.host_speed import reference_ms

ROOT = Path(__file__).resolve().parent.parent
LENGTHS = ("x_F", "y_F", "z_F")


def parser(file: str, doc: str | None) -> argparse.ArgumentParser:
    """The argument parser of the benchmark in `file` (its __file__), described by its docstring,
    with the flags every benchmark has (--csv)."""
    p = argparse.ArgumentParser(prog=f"python -m benchmarks {Path(file).stem}", description=doc,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--csv", type=Path, default=None, metavar="PATH",
                   help="also write the tables printed as CSV: the first to PATH, others beside it "
                        "(benchmarks/common.py)")
    return p


@dataclass
class Table:
    """One table of a benchmark: its columns and its rows of printed cells (strings)."""

    name: str                          # short, added to the CSV's file name when it is not the first
    columns: list[str]
    title: str = ""                    # a line printed above the table
    live: bool = False                 # print each row to stderr as it is added
    rows: list[list[str]] = field(default_factory=list)

    def add(self, *cells: object) -> list[str]:
        if len(cells) != len(self.columns):
            raise ValueError(f"table {self.name}: {len(cells)} cells for {len(self.columns)} columns")
        row = ["—" if c is None else str(c) for c in cells]
        self.rows.append(row)
        if self.live:
            print("| " + " | ".join(row) + " |", file=sys.stderr, flush=True)
        return row

    def markdown(self) -> str:
        """The table in Markdown, its columns padded; a column of numbers is aligned right."""
        cols = [[c, *(r[k] for r in self.rows)] for k, c in enumerate(self.columns)]
        widths = [max(map(len, col)) for col in cols]
        right = [bool(self.rows) and all(_numeric(c) for c in col[1:]) for col in cols]
        line = lambda cells: "| " + " | ".join(c.rjust(w) if r else c.ljust(w)  # noqa: E731
                                               for c, w, r in zip(cells, widths, right)) + " |"
        rule = "|" + "|".join("-" * (w + 1) + (":" if r else "-") for w, r in zip(widths, right)) + "|"
        return "\n".join([line(self.columns), rule, *(line(r) for r in self.rows)])

    def write_csv(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(self.columns)
            w.writerows(self.rows)


def _numeric(cell: str) -> bool:
    return cell in ("—", "") or cell.lstrip("+-−x×≥≤<> ")[:1].isdigit() or cell in ("nan", "inf")


def read_csv(path: Path) -> list[list[str]]:
    """A table written by Table.write_csv: its header row, then its rows."""
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.reader(f))


def host_line(when: str) -> str:
    return (f"host reference {when}: {reference_ms():.1f} ms (benchmarks.host_speed: CPU time of a fixed "
            "Python workload; lower is faster)")


class Run:
    """One benchmark run: prints its tables and writes them as CSV with --csv."""

    def __init__(self, csv_path: Path | None) -> None:
        self.csv_path = csv_path
        self.written: list[Path] = []

    def csv_for(self, table: Table) -> Path | None:
        if self.csv_path is None:
            return None
        if not self.written:
            return self.csv_path
        return self.csv_path.with_name(f"{self.csv_path.stem}-{table.name}{self.csv_path.suffix or '.csv'}")

    def show(self, table: Table) -> None:
        if table.title:
            print(table.title)
        print(table.markdown(), flush=True)
        path = self.csv_for(table)
        if path is not None:
            table.write_csv(path)
            self.written.append(path)


@contextmanager
def start(args: argparse.Namespace) -> Iterator[Run]:
    """The run of a benchmark with these parsed flags, between the host reference before and after."""
    print(host_line("at the start"), flush=True)
    run = Run(getattr(args, "csv", None))
    yield run
    print(host_line("at the end"), flush=True)
    if run.written:
        print("CSV: " + ", ".join(map(str, run.written)), file=sys.stderr)


@contextmanager
def sitl_fleet(count: int = 3, speed_factor: float = 1.0, extra: tuple[str, ...] | list[str] = (),
               truth: bool = True, endpoint: str | None = None) -> Iterator[tuple[object, str | None]]:
    """`mlcs sitl --count N` (vehicle_sitl.testing.sitl_fleet.Fleet) on a free loopback port block
    with `extra` flags, stopped on the way out; yields (fleet, endpoint). With truth the vehicles
    publish their ground truth to endpoint (default tcp/127.0.0.1 on a free port; something must
    listen there: `mlcs fly --listen`, a router; a flight on the default ports is not disturbed);
    without, endpoint is None and they run with --no-truth."""
    from vehicle_sitl.testing.sitl_fleet import Fleet, zenoh_endpoint
    endpoint = (endpoint or zenoh_endpoint()) if truth else None
    fleet = Fleet(count=count, speed_factor=speed_factor,
                  extra=[*extra, *(["--zenoh", endpoint] if truth else ["--no-truth"])]).start()
    try:
        yield fleet, endpoint
    finally:
        fleet.stop()


def peak_mm(rep: dict, key: str) -> float:
    """A report's peak error after T0 of one formation variable, mm (NaN when it has none)."""
    v = (rep.get("errors") or {}).get(key, {}).get("peak")
    return float("nan") if v is None else 1000.0 * v


def peaks_mm(rep: dict, keys: tuple[str, ...] = LENGTHS) -> list[float]:
    return [peak_mm(rep, k) for k in keys]


def sim_report(mission: str, flags: tuple[str, ...] | list[str], out: Path, duration: float | None = None,
               timeout: float = 900.0) -> dict:
    """`mlcs sim MISSION FLAGS --out OUT --quiet [--duration S]` in a child process; its report.json."""
    cmd = [sys.executable, "-m", "ground_station.cli", "sim", mission, *flags, "--out", str(out), "--quiet"]
    if duration is not None:
        cmd += ["--duration", f"{duration:g}"]
    subprocess.run(cmd, cwd=ROOT, check=False, timeout=timeout, stdout=subprocess.DEVNULL)
    return json.loads((out / "report.json").read_text())
