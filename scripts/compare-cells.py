#!/usr/bin/env python3
"""Episode by episode, how far two experiment cells ran the same
(docs/experiment.md, "Where the model stands against the rules, with more
runs"): per scenario and map, how many episodes have the same outcome, the
same duration and trigger count ("identical"), and the first episode index at
which they part. The two cells may come from one run or from two.

Usage: scripts/compare-cells.py A/episodes.jsonl CELL_A B/episodes.jsonl CELL_B
   e.g. scripts/compare-cells.py docs/results/q-run14/episodes.jsonl q-llm docs/results/q-run14/episodes.jsonl q-rules
"""
import json
import sys


def load(path, cell):
    with open(path) as f:
        rows = (json.loads(line) for line in f)
        return {(e["scenario"], e["map"], e["index"]): e for e in rows if e["cell"] == cell}


def same(a, b):
    return a["outcome"] == b["outcome"] and a["triggers"] == b["triggers"] and abs(a["duration_s"] - b["duration_s"]) < 1e-6


def main(path_a, cell_a, path_b, cell_b):
    a, b = load(path_a, cell_a), load(path_b, cell_b)
    keys = sorted(k for k in a if k in b)
    if not keys:
        sys.exit(f"no episode of {cell_a} in {path_a} pairs with one of {cell_b} in {path_b}")
    for scenario in ("static", "dynamic"):
        ks = [k for k in keys if k[0] == scenario]
        if not ks:
            continue
        outcomes = sum(a[k]["outcome"] == b[k]["outcome"] for k in ks)
        identical = sum(same(a[k], b[k]) for k in ks)
        print(f"{scenario:7} {len(ks)} pairs: same outcome {outcomes}, identical {identical}")
        for m in sorted({k[1] for k in ks}):
            mk = [k for k in ks if k[1] == m]
            parted = next((k[2] for k in mk if not same(a[k], b[k])), None)
            print(f"        {m}: identical {sum(same(a[k], b[k]) for k in mk)} of {len(mk)}"
                  + ("" if parted is None else f", parting at index {parted}"))


if __name__ == "__main__":
    if len(sys.argv) != 5:
        sys.exit(__doc__)
    main(*sys.argv[1:])
