#!/usr/bin/env python3
"""Pools the oracle-labelled training-map decisions of many `loadgen
experiment` runs into one decision file per scenario, for `loadgen oracle
--calibrate` (docs/experiment.md, *Sixteen thousand labels*).

Reads each run's `decisions/<cell>-<scenario>-training.jsonl` (the
store-filling episodes) and `-calibration.jsonl` (the calibration's), where
the model answered every request it could, before any threshold. Each file
holds one segment per training map, in `--train-maps` order, its trigger ids
restarting at 1; the record gets that map's name as `map`, so the
leave-one-map-out rule (`--calibration-rule leave-one-map-out`) folds by
map across runs. A file with another number of segments (a map where nothing
fired) cannot be mapped and is left out, and said so.

Only what the calibration reads is kept (the trigger itself, the answers'
JSON and the horizon are dropped; scores rounded to 1e-4), gzipped.

Usage: scripts/pool-labels.py [--cell q-llm] [--maps barn_1,barn_61,...] OUT_DIR RUN_DIR...
writes OUT_DIR/labels-static.jsonl.gz and OUT_DIR/labels-dynamic.jsonl.gz.
"""
import argparse
import gzip
import json
import os
import sys

KEEP = ["trigger_id", "situation", "sim_us", "episode", "applied", "overrode_rules",
        "rules_advice", "model_advice", "model_margin", "fallback_reason"]
TRAIN_MAPS = "barn_1,barn_61,barn_121,barn_181,barn_241"


def slim(record, map_name):
    s = {k: record.get(k) for k in KEEP}
    s["map"] = map_name
    o = record.get("oracle")
    if o:
        r4 = lambda x: None if x is None else round(x, 4)
        s["oracle"] = {
            "candidates": [{"advice": c["advice"], "answer": "", "score": r4(c["score"]), "good": c["good"]}
                           for c in o["candidates"]],
            "best": o["best"], "best_score": r4(o["best_score"]), "no_advice_score": r4(o["no_advice_score"]),
            "tolerance": o["tolerance"], "model_delivered": r4(o.get("model_delivered")),
        }
    return s


def segments(records):
    seg, last, out = -1, None, []
    for r in records:
        if last is None or r["trigger_id"] <= last:
            seg += 1
        last = r["trigger_id"]
        out.append(seg)
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cell", default="q-llm")
    p.add_argument("--maps", default=TRAIN_MAPS)
    p.add_argument("out")
    p.add_argument("runs", nargs="+")
    a = p.parse_args()
    maps = a.maps.split(",")
    os.makedirs(a.out, exist_ok=True)
    for scenario in ["static", "dynamic"]:
        n, files = 0, 0
        with gzip.open(os.path.join(a.out, f"labels-{scenario}.jsonl.gz"), "wt") as out:
            for run in a.runs:
                for part in ["training", "calibration"]:
                    path = os.path.join(run, "decisions", f"{a.cell}-{scenario}-{part}.jsonl")
                    if not os.path.exists(path):
                        continue
                    with open(path) as f:
                        records = [json.loads(line) for line in f if line.strip()]
                    seg = segments(records)
                    if records and seg[-1] + 1 != len(maps):
                        print(f"left out {path}: {seg[-1] + 1} segments, not {len(maps)}", file=sys.stderr)
                        continue
                    files += 1
                    for r, k in zip(records, seg):
                        out.write(json.dumps(slim(r, r.get("map") or maps[k]), separators=(",", ":")) + "\n")
                        n += 1
        print(f"{scenario}: {n} decisions from {files} files")


if __name__ == "__main__":
    main()
