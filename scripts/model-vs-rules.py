#!/usr/bin/env python3
"""The model's answer against the rules' on the *same* triggers
(docs/experiment.md, "Per decision: the oracle").

`loadgen oracle` reports each advisor's regret over the triggers it answered;
the model answers only where calibration lets it, so its regret and the
rules' are over different triggers. This compares them where both exist: for
every oracle-labelled decision whose final answer came from the model
(`answer_source` "llm") and whose rules' answer was also rolled out, the
oracle score of the model's answer minus that of the rules', per policy and
situation, with how many answers differed from the rules' and, of those, how
many scored more than the oracle's tolerance (0.1) better or worse.

Usage: scripts/model-vs-rules.py DECISIONS.jsonl ...
"""
import collections
import json
import sys

TOLERANCE = 0.1


def main(paths):
    rows = collections.defaultdict(list)
    for path in paths:
        policy = path.rsplit("/", 1)[-1].split("-", 1)[0]
        with open(path) as f:
            for line in f:
                r = json.loads(line)
                o = r.get("oracle")
                if not o or r.get("answer_source") != "llm" or not r.get("model_advice"):
                    continue
                score = {c["advice"]: c["score"] for c in o["candidates"]}
                m, ru = score.get(r["model_advice"]), score.get(r.get("rules_advice"))
                if m is None or ru is None:
                    continue
                rows[(policy, r["situation"])].append((m - ru, r["model_advice"] != r["rules_advice"]))
    print("| policy | situation | model answers | mean model − rules | differed | better | worse |")
    print("|---|---|---|---|---|---|---|")
    for (policy, situation), v in sorted(rows.items()):
        gains = [g for g, _ in v]
        differed = [g for g, d in v if d]
        better = sum(1 for g in differed if g > TOLERANCE)
        worse = sum(1 for g in differed if g < -TOLERANCE)
        mean = sum(gains) / len(gains)
        print(f"| {policy} | {situation} | {len(v)} | {mean:+.2f} | {len(differed)} | {better} | {worse} |")


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(sys.argv[1:])
