#!/usr/bin/env python3
"""How long before each collision high-risk avoidance last fired
(docs/experiment.md, "Asking again when the danger remains").

For one cell of a `loadgen experiment` output directory: per scenario, the
collisions, how many came with a high-risk trigger earlier in the same
episode, and how long before the contact the last one fired (within 0.5, 1
and 2 s), with the answer that was driven for it. An episode's end is its
start plus `duration_s` on the simulated clock that the decisions' `sim_us`
counts (one clock per map, episodes back to back); an episode's start is the
sum of the durations before it.

Usage: scripts/high-risk-before-collisions.py OUT CELL   (e.g. out/exp-r8 q-rules)
"""
import collections
import json
import os
import sys


def main(out, cell):
    episodes = collections.defaultdict(list)
    with open(os.path.join(out, "episodes.jsonl")) as f:
        for line in f:
            e = json.loads(line)
            if e["cell"] == cell:
                episodes[(e["scenario"], e["map"])].append(e)
    for scenario in ("static", "dynamic"):
        n = with_hr = 0
        within = collections.Counter()
        answers = collections.Counter()
        for (s, m), eps in sorted(episodes.items()):
            if s != scenario:
                continue
            path = os.path.join(out, "decisions", f"{cell.replace('/', '-')}-{scenario}-{m}.jsonl")
            if not os.path.exists(path):
                sys.exit(f"{path} missing: is {cell} an advised cell of this run?")
            hr = collections.defaultdict(list)
            with open(path) as f:
                for line in f:
                    d = json.loads(line)
                    if d["situation"] == "high_risk_avoidance":
                        hr[d["episode"]].append(d)
            t = 0.0
            for e in sorted(eps, key=lambda e: e["index"]):
                t += e["duration_s"]
                if e["outcome"] != "collision":
                    continue
                n += 1
                last = max(hr.get(e["episode"], []), key=lambda d: d["sim_us"], default=None)
                if last is None:
                    continue
                with_hr += 1
                before = t - last["sim_us"] / 1e6
                for limit in (0.5, 1.0, 2.0):
                    within[limit] += before <= limit
                answers[f'{last["applied"]}: {last["applied_advice"]}'] += 1
        if n:
            print(f"{scenario:7} {cell}: {n} collisions, {with_hr} after a high-risk trigger in the episode; "
                  f"the last one within 0.5 / 1 / 2 s of the contact: {within[0.5]} / {within[1.0]} / {within[2.0]}")
            print("        last high-risk answer driven: " + ", ".join(f"{k} ×{v}" for k, v in answers.most_common()))


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(*sys.argv[1:])
