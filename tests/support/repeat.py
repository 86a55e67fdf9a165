"""Run every test file alone, round after round, and list every test that ever failed.

Each test file runs in a pytest process of its own, one file at a time (pytest-randomly still
varies the order inside it); a JUnit file per file and round records each test. A round that
was interrupted goes on where it stopped: a file whose JUnit file exists is not run again.

    python -m tests.support.repeat run --rounds 20 --results out/repeat     # or: make repeat
    python -m tests.support.repeat report --results out/repeat

``report`` prints, as JSON, the rounds each file has run, the fewest runs of any test, and
every test that failed or errored with the round and the first line of its message.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from collections import Counter, defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_files(root: Path = ROOT) -> list[Path]:
    """Every test module under ``tests/``, in a fixed order."""
    return sorted((root / "tests").rglob("test_*.py"))


def junit_path(results: Path, round_: int, test_file: Path, root: Path = ROOT) -> Path:
    """Where round ``round_`` keeps the JUnit file of ``test_file``."""
    name = test_file.relative_to(root).as_posix().replace("/", "_")
    return results / f"r{round_}" / f"{name}.xml"


def run_rounds(results: Path, rounds: int, root: Path = ROOT) -> None:
    """Rounds 1..``rounds`` of every test file under ``root``, each file alone; one line per file
    in ``results/log``."""
    for round_ in range(1, rounds + 1):
        for test_file in test_files(root):
            junit = junit_path(results, round_, test_file, root)
            if junit.exists():
                continue
            junit.parent.mkdir(parents=True, exist_ok=True)
            started = time.monotonic()
            with open(junit.with_suffix(".out"), "wb") as out:
                rc = subprocess.call(
                    [sys.executable, "-m", "pytest", "-q", str(test_file), f"--junitxml={junit}"],
                    cwd=root,
                    stdout=out,
                    stderr=subprocess.STDOUT,
                )
            line = f"{round_} {test_file.relative_to(root)} rc={rc} {time.monotonic() - started:.0f}s"
            with open(results / "log", "a") as log:
                log.write(line + "\n")
            print(line, flush=True)


def report(results: Path) -> dict:
    """What the rounds in ``results`` found (see the module docstring)."""
    runs: Counter[str] = Counter()
    rounds_per_file: Counter[str] = Counter()
    failures: dict[str, list[dict]] = defaultdict(list)
    for junit in sorted(results.glob("r*/*.xml")):
        round_ = int(junit.parent.name[1:])
        try:
            cases = list(ET.parse(junit).getroot().iter("testcase"))
        except ET.ParseError:  # a file being written, or cut off by a killed run
            continue
        rounds_per_file[junit.stem] += 1
        for case in cases:
            test = f"{case.get('classname')}::{case.get('name')}"
            runs[test] += 1
            for kind in ("failure", "error"):
                found = case.find(kind)
                if found is not None:
                    message = (found.get("message") or "").splitlines()
                    failures[test].append({"round": round_, "kind": kind, "message": message[0] if message else ""})
    return {
        "rounds_per_file": {
            "min": min(rounds_per_file.values(), default=0),
            "max": max(rounds_per_file.values(), default=0),
        },
        "tests": len(runs),
        "fewest_runs_of_a_test": min(runs.values(), default=0),
        "failed": {test: {"runs": runs[test], "failures": found} for test, found in sorted(failures.items())},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.support.repeat", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser("run", help="run the rounds (goes on where an earlier run stopped)")
    run.add_argument("--rounds", type=int, default=20, help="rounds of every test file (default 20)")
    run.add_argument("--results", type=Path, default=ROOT / "out" / "repeat", help="where the JUnit files go")
    show = commands.add_parser("report", help="print what the rounds found, as JSON")
    show.add_argument("--results", type=Path, default=ROOT / "out" / "repeat")
    args = parser.parse_args(argv)
    if args.command == "run":
        if args.rounds < 1:
            parser.error("--rounds must be at least 1")
        args.results.mkdir(parents=True, exist_ok=True)
        run_rounds(args.results, args.rounds)
    print(json.dumps(report(args.results), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
