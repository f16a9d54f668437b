"""Before/after tables over several interleaved pairs of bench runs: docs/BEFORE_AFTER.md.

On a shared 2-core machine one run of `bench_service.py` or `bench_training.py`
moves by more than the 10% an issue may allow (the same code measured twice
has differed by 30%), so a single before/after pair cannot tell a regression
from a noisy minute. This script takes the `--json` files of runs made in
turns (before, after, before, after, ...) from the two trees, and reports per
pair and as the median over pairs:

* service figures 1-4: each figure's own ratio to its floor (measured on the
  same server in the same run), after / before;
* training rows b-d: member-steps/s after / before, and the same normalised
  by row a (the plain loop: the bench's own code over each tree's pendulum env,
  whose step costs the same in both, so it measures what the machine gave each
  run).

    python bench/before_after.py \\
        --service is_before1.json is_after1.json --service is_before2.json is_after2.json \\
        --training ib_before1.json ib_after1.json --training ib_before2.json ib_after2.json \\
        --note "before: commit X; after: commit Y"
"""

from __future__ import annotations

import argparse
import json
import shlex
import statistics
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))

from bench_service import _fmt, _headline, _table  # noqa: E402

DOC = ROOT / "docs" / "BEFORE_AFTER.md"


def _load(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text())


def service_rows(pairs: list[tuple[dict[str, Any], dict[str, Any]]]) -> list[list[str]]:
    """Per headline figure: its ratio to the floor before and after in each pair, the
    after / before of those ratios, and their median."""
    names = [name for name, _, _ in _headline(pairs[0][0])]
    rows = []
    for i, name in enumerate(names):
        changes = []
        cells = []
        for before, after in pairs:
            rb, ra = _headline(before)[i][2], _headline(after)[i][2]
            changes.append(ra / rb)
            cells.append(f"{rb:.3f} -> {ra:.3f} ({ra / rb:.2f})")
        rows.append([name, *cells, f"{statistics.median(changes):.2f}"])
    for i, name in enumerate(names):  # what each figure measured, beside its ratio
        if name.startswith(("1'", "2'")):
            continue  # server CPU rows: their measured value is the row above's input
        changes, cells = [], []
        for before, after in pairs:
            mb, ma = _headline(before)[i][1], _headline(after)[i][1]
            changes.append(ma / mb)
            cells.append(f"{_fmt(mb)} -> {_fmt(ma)} ({ma / mb:.2f})")
        rows.append([f"measured: {name.split(' (ratio')[0]}", *cells,
                     f"{statistics.median(changes):.2f}"])
    return rows


def in_process_rows(pairs: list[tuple[dict[str, Any], dict[str, Any]]]) -> list[list[str]]:
    """In-process costs (us per call), median over the runs of each tree; a row only one
    tree has (the parts issues 8 and 10 added) shows '-' for the other."""
    def medians(runs: list[dict[str, Any]]) -> dict[str, float]:
        by: dict[str, list[float]] = {}
        for res in runs:
            for label, us in res["in_process"]:
                by.setdefault(label, []).append(us)
        return {label: statistics.median(v) for label, v in by.items()}

    before = medians([b for b, _ in pairs])
    after = medians([a for _, a in pairs])
    labels = list(before) + [label for label in after if label not in before]
    return [[label, _fmt(before[label]) if label in before else "-",
             _fmt(after[label]) if label in after else "-",
             f"{after[label] / before[label]:.2f}" if label in before and label in after
             else ""] for label in labels]


def training_rows(pairs: list[tuple[dict[str, Any], dict[str, Any]]]) -> list[list[str]]:
    """Per row: member-steps/s after / before in each pair, raw and normalised by row a."""
    def rate(res: dict[str, Any], i: int) -> float:
        return float(res["rows"][i]["member_steps_per_s"])

    rows = []
    for i, row in enumerate(pairs[0][0]["rows"]):
        raw, norm, cells = [], [], []
        for before, after in pairs:
            r = rate(after, i) / rate(before, i)
            n = r / (rate(after, 0) / rate(before, 0))
            raw.append(r)
            norm.append(n)
            cells.append(f"{rate(before, i):,.0f} -> {rate(after, i):,.0f} ({r:.2f}; {n:.2f})")
        rows.append([row["name"], *cells, f"{statistics.median(raw):.2f}",
                     f"{statistics.median(norm):.2f}" if i else "1.00"])
    return rows


def render(service: list[tuple[dict[str, Any], dict[str, Any]]],
           training: list[tuple[dict[str, Any], dict[str, Any]]], note: str,
           command: str) -> str:
    out = ["# Before / after over interleaved pairs of bench runs", "",
           "Written by `bench/before_after.py`. Command:", "", "```sh", command, "```", ""]
    if note:
        out += [note, ""]
    if service:
        dates = ", ".join(f"{b['date'][:19]} / {a['date'][:19]}" for b, a in service)
        out += ["## Service (`bench/bench_service.py`)", "",
                f"Pairs (before / after start): {dates}. Each cell: the figure's ratio to "
                "its floor before -> after (after / before).", "",
                _table(["figure", *[f"pair {k + 1}" for k in range(len(service))],
                        "median after / before"], service_rows(service)), "",
                "In-process costs per call (us, one thread; median over the runs of each "
                "tree):", "",
                _table(["work", "before", "after", "after / before"],
                       in_process_rows(service)), ""]
    if training:
        out += ["## Training (`bench/bench_training.py`)", "",
                "Each cell: member-steps/s before -> after (after / before; the same "
                "normalised by row a, the plain loop: the bench's own code, so it measures "
                "what the machine gave each run).",
                "",
                _table(["row", *[f"pair {k + 1}" for k in range(len(training))],
                        "median after / before", "median, normalised by row a"],
                       training_rows(training)), ""]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--service", nargs=2, action="append", default=[], type=Path,
                   metavar=("BEFORE", "AFTER"), help="--json files of one bench_service pair")
    p.add_argument("--training", nargs=2, action="append", default=[], type=Path,
                   metavar=("BEFORE", "AFTER"), help="--json files of one bench_training pair")
    p.add_argument("--note", default="", help="a paragraph on what before and after are")
    p.add_argument("--out", type=Path, default=DOC)
    args = p.parse_args(argv)
    if not args.service and not args.training:
        p.error("give at least one --service or --training pair")
    shown = list(sys.argv[1:] if argv is None else argv)
    for i, a in enumerate(shown[:-1]):
        if a == "--note":
            shown[i + 1] = "<the paragraph below>"
    command = "python bench/before_after.py " + shlex.join(shown)
    service = [(_load(b), _load(a)) for b, a in args.service]
    training = [(_load(b), _load(a)) for b, a in args.training]
    args.out.write_text(render(service, training, args.note, command))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
