#!/usr/bin/env python3
"""Pools the Q cells of several `loadgen experiment` runs (docs/experiment.md,
"Three runs pooled"): per scenario, each cell's success and collision rate
over all runs, and the paired differences Q+LLM - Q, Q+rules - Q and
Q+LLM - Q+rules (pairs: same run, map and episode) with a percentile
bootstrap 95 % interval (10 000 resamples, seed 1) over the pooled pairs.

The bootstrap treats the pairs as independent; the episodes of one run share
that run's store and calibration, so the interval is narrower than one that
resampled whole runs (three runs are too few for that).

Usage: scripts/pool-runs.py RUN1/episodes.jsonl RUN2/episodes.jsonl ...
"""
import json
import random
import sys

CELLS = ("q", "q-llm", "q-rules")


def load(paths):
    d = {}
    for r, path in enumerate(paths):
        with open(path) as f:
            for line in f:
                e = json.loads(line)
                if e["cell"] in CELLS:
                    d[(r, e["cell"], e["scenario"], e["map"], e["index"])] = e["outcome"]
    return d


def main(paths):
    d = load(paths)
    rng = random.Random(1)
    for scenario in ("static", "dynamic"):
        for c in CELLS:
            v = [o for (_, cc, s, _, _), o in d.items() if cc == c and s == scenario]
            if v:
                print(f"{scenario:7} {c:8} n={len(v):3} success {100 * v.count('success') / len(v):5.1f} %"
                      f"  collision {100 * v.count('collision') / len(v):5.1f} %")
        for a, b in (("q-llm", "q"), ("q-rules", "q"), ("q-llm", "q-rules")):
            p = [((o == "success") - (d[(r, b, s, m, i)] == "success"),
                  (o == "collision") - (d[(r, b, s, m, i)] == "collision"))
                 for (r, c, s, m, i), o in d.items() if c == a and s == scenario and (r, b, s, m, i) in d]
            if not p:
                continue
            n = len(p)
            out = []
            for k in (0, 1):
                mean = 100 * sum(x[k] for x in p) / n
                boot = sorted(100 * sum(p[rng.randrange(n)][k] for _ in range(n)) / n for _ in range(10000))
                out.append(f"{mean:+5.1f} [{boot[250]:+5.1f}, {boot[9749]:+5.1f}]")
            print(f"{scenario:7} {a} - {b}: pairs {n}  success {out[0]}  collision {out[1]}")


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(sys.argv[1:])
