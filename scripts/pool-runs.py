#!/usr/bin/env python3
"""Pools the Q cells of several `loadgen experiment` runs (docs/experiment.md,
"Three runs pooled"): per scenario, each cell's success and collision rate
over all runs, and the paired differences Q+LLM - Q, Q+rules - Q and
Q+LLM - Q+rules (pairs: same run, map and episode) with a percentile
bootstrap 95 % interval (10 000 resamples, seed 1) over the pooled pairs.

The first interval treats the pairs as independent. The episodes of one run
and map are not: they share that run's store and calibration and follow each
other on one Q-table, and one different answer early on changes every later
episode of that map. The second interval ("blocks") resamples whole
(run, map) blocks of pairs instead, so it is the one to quote when the pairs
come from several runs; with few runs it is itself too narrow. Then the
difference per run, for the spread between runs.

Usage: scripts/pool-runs.py [--dqn] RUN1/episodes.jsonl RUN2/episodes.jsonl ...

--dqn: the DQN cells (dqn, dqn-llm, dqn-rules) instead of the Q cells.
"""
import json
import random
import sys


def load(paths, cells):
    d = {}
    for r, path in enumerate(paths):
        with open(path) as f:
            for line in f:
                e = json.loads(line)
                if e["cell"] in cells:
                    d[(r, e["cell"], e["scenario"], e["map"], e["index"])] = e["outcome"]
    return d


def interval(rng, blocks, k):
    """Mean difference (points) and the 95 % percentile intervals of pairs
    resampled one by one and of (run, map) blocks resampled whole."""
    pairs = [x for b in blocks for x in b]
    n = len(pairs)
    mean = 100 * sum(x[k] for x in pairs) / n
    boot = sorted(100 * sum(pairs[rng.randrange(n)][k] for _ in range(n)) / n for _ in range(10000))
    block_boot = []
    for _ in range(10000):
        pick = [blocks[rng.randrange(len(blocks))] for _ in blocks]
        m = sum(len(b) for b in pick)
        block_boot.append(100 * sum(x[k] for b in pick for x in b) / m)
    block_boot.sort()
    return (f"{mean:+5.1f} [{boot[250]:+5.1f}, {boot[9749]:+5.1f}]"
            f" blocks [{block_boot[250]:+5.1f}, {block_boot[9749]:+5.1f}]")


def main(paths, base):
    cells = (base, f"{base}-llm", f"{base}-rules")
    d = load(paths, cells)
    rng = random.Random(1)
    for scenario in ("static", "dynamic"):
        for c in cells:
            v = [o for (_, cc, s, _, _), o in d.items() if cc == c and s == scenario]
            if v:
                print(f"{scenario:7} {c:8} n={len(v):3} success {100 * v.count('success') / len(v):5.1f} %"
                      f"  collision {100 * v.count('collision') / len(v):5.1f} %")
        for a, b in ((cells[1], base), (cells[2], base), (cells[1], cells[2])):
            blocks = {}
            for (r, c, s, m, i), o in d.items():
                if c == a and s == scenario and (r, b, s, m, i) in d:
                    o2 = d[(r, b, s, m, i)]
                    blocks.setdefault((r, m), []).append(((o == "success") - (o2 == "success"),
                                                           (o == "collision") - (o2 == "collision")))
            if not blocks:
                continue
            ordered = [blocks[key] for key in sorted(blocks)]
            n = sum(len(x) for x in ordered)
            out = [interval(rng, ordered, k) for k in (0, 1)]
            print(f"{scenario:7} {a} - {b}: pairs {n}  success {out[0]}  collision {out[1]}")
            runs = {}
            for (r, _), pairs in sorted(blocks.items()):
                runs.setdefault(r, []).extend(x[0] for x in pairs)
            print(f"{'':7}   success per run: "
                  + " ".join(f"{100 * sum(v) / len(v):+.0f}" for _, v in sorted(runs.items())))


if __name__ == "__main__":
    args = sys.argv[1:]
    base = "q"
    if args[:1] == ["--dqn"]:
        args, base = args[1:], "dqn"
    if not args:
        sys.exit(__doc__)
    main(args, base)
