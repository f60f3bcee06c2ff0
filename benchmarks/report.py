#!/usr/bin/env python3
"""Aggregates the benchmark result files of benchmarks/run-all.sh into one JSON and one table.

    python3 benchmarks/report.py RESULTS_DIR [--json docs/benchmarks.json] [--md docs/benchmarks.md]
                                 [--previous docs/benchmarks.json] [--meta run.json]

Every RESULTS_DIR/*.json is one benchmark in this schema (each script under benchmarks/ writes it):

    {"name": "label", "title": "...", "runs": 5,
     "rows": [{"metric": "...", "ours": "...", "peer": "...",
               "ours_s": [seconds per run], "peer_s": [seconds per run], "goal_speedup": 50.0 | null}],
     "checks": {...}, "notes": ["..."]}
    or {"name": "...", "skipped": "why"} / {"name": "...", "failed": "why"}

A row's speedup is median(peer_s) / median(ours_s): above 1 unimem is faster. A goal "at most 2x a bare
scan" is goal_speedup 0.5. A row regressed when its speedup fell by more than 10 % against the same
benchmark and metric in --previous (the table this run replaces) and its whole range moved: this run's
best speedup (fastest ours over slowest peer) is below the previous table's median.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import statistics
import sys


def speedups(row):
    o, p = row["ours_s"], row["peer_s"]
    med = statistics.median(p) / statistics.median(o)
    return med, min(p) / max(o), max(p) / min(o)


def fmt_s(xs):
    med = statistics.median(xs)
    unit, k = ("ms", 1e3) if med < 1 else ("s", 1.0)
    dec = 1 if unit == "ms" and med * k >= 10 else (2 if unit == "s" else 2)
    return f"{med * k:.{dec}f} {unit} ({min(xs) * k:.{dec}f}–{max(xs) * k:.{dec}f})"


def fmt_x(x):
    return f"{x:.2f}×" if x < 10 else f"{x:.1f}×"


def atomic_write(path, text):
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results")
    ap.add_argument("--json", default="docs/benchmarks.json")
    ap.add_argument("--md", default="docs/benchmarks.md")
    ap.add_argument("--previous", default="docs/benchmarks.json")
    ap.add_argument("--meta", help="run facts (machine, commit, date, load) written by run-all.sh")
    a = ap.parse_args()

    files = sorted(glob.glob(os.path.join(a.results, "*.json")))
    if not files:
        sys.exit(f"report: no result files in {a.results}")
    benches = []
    for f in files:
        try:
            b = json.load(open(f))
        except (OSError, json.JSONDecodeError) as e:
            sys.exit(f"report: {f}: {e}")
        if "name" not in b:
            sys.exit(f"report: {f}: no \"name\"")
        # when and where this benchmark last ran (run-all.sh writes meta/<name>.json beside run.json)
        m = os.path.join(os.path.dirname(a.meta), f"{b['name']}.json") if a.meta else None
        if m and os.path.exists(m):
            b["measured"] = json.load(open(m))
        for i, r in enumerate(b.get("rows", [])):
            for k in ("metric", "ours_s", "peer_s"):
                if k not in r:
                    sys.exit(f"report: {f}: rows[{i}] has no \"{k}\"")
            if not r["ours_s"] or not r["peer_s"] or min(r["ours_s"]) <= 0 or min(r["peer_s"]) <= 0:
                sys.exit(f"report: {f}: rows[{i}] ({r['metric']}): empty or non-positive times")
            r["speedup"], r["speedup_min"], r["speedup_max"] = speedups(r)
            g = r.get("goal_speedup")
            r["goal_met"] = None if g is None else r["speedup"] >= g
        benches.append(b)

    prev = {}
    if a.previous and os.path.exists(a.previous):
        try:
            for b in json.load(open(a.previous)).get("benchmarks", []):
                for r in b.get("rows", []):
                    if "speedup" in r:
                        prev[(b["name"], r["metric"])] = r["speedup"]
        except (OSError, json.JSONDecodeError) as e:
            sys.exit(f"report: previous table {a.previous}: {e}")
    regressed = []
    for b in benches:
        for r in b.get("rows", []):
            p = prev.get((b["name"], r["metric"]))
            r["previous_speedup"] = p
            r["regressed"] = p is not None and r["speedup"] < 0.9 * p and r["speedup_max"] < p
            if r["regressed"]:
                regressed.append(f"{b['name']}: {r['metric']}: {fmt_x(p)} → {fmt_x(r['speedup'])}")

    meta = json.load(open(a.meta)) if a.meta else {}
    doc = {"meta": meta, "benchmarks": benches, "regressed": regressed}
    atomic_write(a.json, json.dumps(doc, indent=1) + "\n")

    L = ["# Benchmarks", "",
         "Made by `benchmarks/run-all.sh` (release build; every baseline runs in the same command, the two "
         "sides interleaved). Do not edit by hand: rerun it. Speedup = median peer time / median unimem "
         "time (above 1: unimem is faster); the range beside it is fastest-against-slowest both ways. A goal "
         "written as ≥ 0.5× against a bare scan means \"at most 2× the scan\".", ""]
    if meta:
        L += [f"- machine: {meta.get('machine', '?')}",
              f"- commit: `{meta.get('commit', '?')}`{' (with uncommitted changes)' if meta.get('dirty') else ''}",
              f"- date: {meta.get('date', '?')}",
              f"- load average before / after: {meta.get('load_before', '?')} / {meta.get('load_after', '?')}",
              f"- runs per figure: {meta.get('runs', '?')}"]
        if meta.get("only"):
            carried = [b["name"] for b in benches if b["name"] not in meta["only"]]
            L += [f"- this run measured: {', '.join(meta['only'])}"
                  + (f"; carried from earlier runs (their date and commit are under their headings): "
                     f"{', '.join(carried)}" if carried else "")]
        L += [""]
    met = sum(1 for b in benches for r in b.get("rows", []) if r["goal_met"])
    goals = sum(1 for b in benches for r in b.get("rows", []) if r["goal_met"] is not None)
    L += [f"**Goals met: {met} of {goals}.** "
          + (f"**Regressed against the previous table: {len(regressed)}** ({'; '.join(regressed)})."
             if regressed else ("No figure regressed against the previous table." if prev else
                                "No previous table to compare with.")), ""]
    L += ["| benchmark | measurement | unimem | peer | speedup | goal | previous |",
          "|---|---|---|---|---|---|---|"]
    for b in benches:
        if "rows" not in b:
            why = b.get("skipped") or b.get("failed") or "no rows"
            L.append(f"| {b['name']} | {'skipped' if 'skipped' in b else 'FAILED'}: {why} | | | | | |")
            continue
        for r in b["rows"]:
            g = r.get("goal_speedup")
            goal = "—" if g is None else f"≥ {fmt_x(g)} {'✅' if r['goal_met'] else '❌'}"
            pv = "—" if r["previous_speedup"] is None else fmt_x(r["previous_speedup"]) + (" ⚠ regressed" if r["regressed"] else "")
            L.append(f"| {b['name']} | {r['metric']} | {fmt_s(r['ours_s'])} | {fmt_s(r['peer_s'])} | "
                     f"**{fmt_x(r['speedup'])}** ({fmt_x(r['speedup_min'])}–{fmt_x(r['speedup_max'])}) | {goal} | {pv} |")
    L.append("")
    for b in benches:
        L += [f"## {b['name']}: {b.get('title', '')}", ""]
        m = b.get("measured")
        L.append(f"- measured: {m.get('date', '?')}, commit `{m.get('commit', '?')}`"
                 f"{' (with uncommitted changes)' if m.get('dirty') else ''}, load before {m.get('load_before', '?')}"
                 if m else "- measured: in an earlier run that kept no record of its date")
        for r in b.get("rows", []):
            L.append(f"- {r['metric']}: unimem = {r.get('ours', '?')}; peer = {r.get('peer', '?')}.")
        if b.get("checks"):
            L.append("- checks: " + ", ".join(f"{k} = {json.dumps(v)}" for k, v in b["checks"].items()))
        for n in b.get("notes", []):
            L.append(f"- {n}")
        if "skipped" in b or "failed" in b:
            L.append(f"- {'skipped' if 'skipped' in b else 'failed'}: {b.get('skipped') or b.get('failed')}")
        L.append("")
    atomic_write(a.md, "\n".join(L))
    print(f"report: {len(benches)} benchmarks, goals met {met}/{goals}, regressed {len(regressed)} -> {a.md}, {a.json}")


if __name__ == "__main__":
    main()
