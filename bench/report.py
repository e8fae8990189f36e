"""Markdown rows for BENCHMARKS.md from bench JSON files, so the page quotes the JSON and nothing else.

Each row: the figure, its value, the target and whether it is met, the card (or CPU), the date, the commit and
the command, all read from the file. `met` compares only targets of the form "<= X" / ">= X" with the same unit
family (s/min, ms, x, fps, GB); anything else is left blank.

    python -m bench.report bench/out/*.json            # one table for all files
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

_SCALE = {"s": ("s", 1.0), "min": ("s", 60.0), "ms": ("ms", 1.0), "x": ("x", 1.0), "fps": ("fps", 1.0),
          "GB": ("GB", 1.0), "masks/s": ("masks/s", 1.0)}


def target_met(value: float | None, unit: str, target: str) -> bool | None:
    """'<= 6 min (360 s)' against 300 s -> True; None when the target cannot be read in the value's unit."""
    m = re.match(r"\s*(<=|>=)\s*([0-9.]+)\s*([A-Za-z/]+)", target or "")
    if value is None or m is None or unit not in _SCALE or m.group(3) not in _SCALE:
        return None
    fam_v, k_v = _SCALE[unit]
    fam_t, k_t = _SCALE[m.group(3)]
    if fam_v != fam_t:
        return None
    v, t = value * k_v, float(m.group(2)) * k_t
    return v <= t if m.group(1) == "<=" else v >= t


def where(doc: dict) -> str:
    hw = doc["hardware"]
    return hw.get("gpu") or f"CPU {hw['cpu']} ({hw['cpu_count']} cores)"


def rows(doc: dict) -> list[str]:
    out = []
    commit = (doc.get("git") or {}).get("commit") or "?"
    for key, r in doc["results"].items():
        v = r.get("value")
        met = target_met(v, r.get("unit", ""), r.get("target", ""))
        shown = "n/a" if v is None else f"{v:.4g} {r.get('unit', '')}".strip()
        flag = {True: "met", False: "**missed**", None: ""}[met]
        what = r.get("what", key) + (f" ({r['note']})" if r.get("note") else "")
        out.append(f"| {what} | {shown} | {r.get('target', '')} {flag} | {where(doc)} | {doc['date'][:16]} | "
                   f"{commit[:7]} | `{doc['command']}` |")
    return out


def table(docs: list[dict]) -> str:
    head = ["| figure | value | target | hardware | date (UTC) | commit | command |",
            "|---|---|---|---|---|---|---|"]
    return "\n".join(head + [r for d in docs for r in rows(d)])


def main(argv: list[str] | None = None) -> str:
    paths = [Path(a) for a in (argv if argv is not None else sys.argv[1:])]
    if not paths:
        raise SystemExit("usage: python -m bench.report FILE.json [...]")
    docs = [json.loads(p.read_text()) for p in paths]
    for p, d in zip(paths, docs):
        if not isinstance(d.get("results"), dict):
            print(f"report: {p}: no results table (bench/parity.py writes its own comparison); skipped",
                  file=sys.stderr)
    text = table([d for d in docs if isinstance(d.get("results"), dict)])
    print(text)
    return text


if __name__ == "__main__":
    main()
