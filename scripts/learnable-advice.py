#!/usr/bin/env python3
"""How much of the oracle's choice can an advisor learn that sees only the
trigger? (docs/experiment.md, *What an advisor could learn at 12 s*.)

Reads oracle-labelled decision files (`loadgen sim --oracle --decisions`,
e.g. `make lora LORA_HORIZON_MS=12000 LORA_OUT=out/lora-h12`, whose files are
named `<method>-<scenario>-<map>.jsonl`) and, per situation, folds them by
map: each map in turn is held out, advisors are fitted on the others, and
each picks a candidate at every held-out trigger. Reported, per advisor and
scenario: the mean regret (the oracle's best score minus the chosen one's)
and the mean gain over the rules' answer (its score minus the rules'), with
a 95 % normal interval over the held-out triggers.

Advisors:
- rules: the rule-based advisor's answer (as recorded);
- oracle: the label's best (hindsight; the ceiling);
- table: per rules' answer, the candidate with the best mean score on the
  other maps (at least 5 labels; else the rules');
- knn: 25 nearest training decisions' scores per candidate, on standardised
  features;
- gbm: gradient-boosted trees predicting a candidate's score (less the
  decision's mean) from the features and the candidate.

The features are what a trigger frame carries (the three readings, the goal
bearing, the Q-values, the last action, the policy, the situation's
context), so the learners see what the prompt shows and nothing of the
future. Fitting a learner here, not in the crates, because this is an
offline question about the labels (is the oracle's gain learnable at all?),
not a component of the robot. Needs numpy and scikit-learn
(`pip install scikit-learn`).

With `--test DIR`, the advisors are fitted on all of DECISIONS_DIR and
tested on DIR's decisions instead (other worlds).

Usage: scripts/learnable-advice.py DECISIONS_DIR [--test DIR] [SITUATION...]
(default situations: high_risk_avoidance navigation_optimization deadlock_resolution;
also adaptive_speed, adaptive_exploration, q_table_enhancement)
"""
import collections
import glob
import json
import math
import os
import sys

try:
    import numpy as np
    from sklearn.ensemble import HistGradientBoostingRegressor
    from sklearn.neighbors import KNeighborsRegressor
except ImportError as e:
    sys.exit(f"learnable-advice: needs numpy and scikit-learn ({e}); pip install scikit-learn")

ACTIONS = ["Forward", "Left", "Right", "Stop"]
DEFAULT_SITUATIONS = ["high_risk_avoidance", "navigation_optimization", "deadlock_resolution"]


def features(r):
    """What the trigger frame shows, as numbers."""
    t = r["trigger"]
    q = t.get("q") or [0.0] * 4
    f = [*t["distances_mm"], t["goal_bearing_cdeg"], *q]
    f += [1.0 if t["last_action"] == a else 0.0 for a in ACTIONS]
    f.append(1.0 if t["policy"] == "QLearning" else 0.0)
    (kind, c), = t["context"].items()
    if kind == "HighRiskAvoidance":
        f += [(c["critical_mask"] >> i) & 1 for i in range(3)]
    elif kind == "NavigationOptimization":
        f += [c["margin"]] + [1.0 if c["recent_actions"][-1:] == [a] else 0.0 for a in ACTIONS]
    elif kind == "DeadlockResolution":
        f += [c["progress_mm"], len(set(c["recent_states"]))]
    elif kind == "AdaptiveSpeed":
        f += [c["speed"], c["obstacle_density"]]
    elif kind == "AdaptiveExploration":
        rewards = c["recent_rewards"] or [0.0]
        half = len(rewards) // 2
        f += [c["epsilon"], sum(rewards) / len(rewards), sum(rewards[half:]) - sum(rewards[:half])]
    elif kind == "QTableEnhancement":
        f += [len(c["low_q"]), min((e["q"] for e in c["low_q"]), default=0.0)]
    return f


def read(directory):
    """situation -> [(map, scenario, record)] of the labelled records."""
    by_situation = collections.defaultdict(list)
    files = sorted(glob.glob(os.path.join(directory, "*.jsonl")))
    if not files:
        sys.exit(f"learnable-advice: no *.jsonl in {directory}")
    skipped = 0
    for path in files:
        stem = os.path.basename(path)[: -len(".jsonl")]
        parts = stem.split("-")
        if len(parts) < 3 or parts[-2] not in ("static", "dynamic"):
            sys.exit(f"learnable-advice: {path} is not named <method>-<scenario>-<map>.jsonl")
        world, scenario = parts[-1], parts[-2]
        with open(path) as fh:
            for line in fh:
                try:
                    r = json.loads(line)
                    if not (r.get("oracle") and r.get("trigger")):
                        continue
                    features(r)  # a trigger of another shape is dropped here, counted
                    scores = {c["advice"]: float(c["score"]) for c in r["oracle"]["candidates"]}
                    if not scores or r["oracle"]["best"] not in scores:
                        raise ValueError("no candidates, or a best that is not one")
                except (json.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError):
                    skipped += 1
                    continue
                by_situation[r["situation"]].append((world, scenario, r))
    if skipped:
        print(f"learnable-advice: {skipped} malformed lines or records skipped", file=sys.stderr)
    return by_situation


def fold(train, test, candidates):
    """Advisors fitted on the `train` records; yields (advisor, regret, gain
    over the rules, scenario) per `test` decision."""
    index = {c: i for i, c in enumerate(candidates)}

    def rows(r):
        f = features(r)
        out = []
        for c in r["oracle"]["candidates"]:
            one_hot = [0.0] * len(candidates)
            if c["advice"] in index:
                one_hot[index[c["advice"]]] = 1.0
            out.append(f + one_hot)
        return out

    xs, ys = [], []
    table = collections.defaultdict(lambda: collections.defaultdict(list))
    for _, _, r in train:
        cs = r["oracle"]["candidates"]
        mean = sum(c["score"] for c in cs) / len(cs)
        xs += rows(r)
        ys += [c["score"] - mean for c in cs]
        for c in cs:
            table[r["rules_advice"]][c["advice"]].append(c["score"] - mean)
    if not xs:
        return
    x, y = np.array(xs), np.array(ys)
    gbm = HistGradientBoostingRegressor(max_iter=200, learning_rate=0.05, max_leaf_nodes=15,
                                        min_samples_leaf=40, random_state=0).fit(x, y)
    mu, sd = x.mean(0), x.std(0) + 1e-9
    knn = KNeighborsRegressor(n_neighbors=25).fit((x - mu) / sd, y)
    for _, scenario, r in test:
        cs = r["oracle"]["candidates"]
        score = {c["advice"]: c["score"] for c in cs}
        rules = r.get("rules_advice")
        if rules not in score:
            continue
        xt = np.array(rows(r))
        counts = table.get(rules, {})
        learned = [a for a in score if len(counts.get(a, [])) >= 5]
        choice = {
            "rules": rules,
            "oracle": r["oracle"]["best"],
            "table": max(learned, key=lambda a: np.mean(counts[a])) if learned else rules,
            "knn": cs[int(np.argmax(knn.predict((xt - mu) / sd)))]["advice"],
            "gbm": cs[int(np.argmax(gbm.predict(xt)))]["advice"],
        }
        best = r["oracle"]["best_score"]
        for advisor, answer in choice.items():
            yield advisor, best - score[answer], score[answer] - score[rules], scenario


def main():
    args = sys.argv[1:]
    test_dir = None
    if "--test" in args:
        i = args.index("--test")
        if i + 1 >= len(args):
            sys.exit(__doc__)
        test_dir = args[i + 1]
        del args[i : i + 2]
    if not args:
        sys.exit(__doc__)
    by_situation = read(args[0])
    tests = read(test_dir) if test_dir else None
    situations = args[1:] or DEFAULT_SITUATIONS
    worlds = sorted({w for v in by_situation.values() for w, _, _ in v})
    if tests is None:
        print(f"{len(worlds)} maps, each held out in turn: {', '.join(worlds)}")
    else:
        print(f"fitted on {len(worlds)} maps of {args[0]}, tested on {test_dir}")
    for situation in situations:
        records = by_situation.get(situation, [])
        test = tests.get(situation, []) if tests is not None else records
        candidates = sorted({c["advice"] for _, _, r in records + test for c in r["oracle"]["candidates"]})
        print(f"\n{situation}: {len(records)} labelled decisions, {len(test)} tested, "
              f"{len(candidates)} candidate answers")
        results = collections.defaultdict(list)
        if tests is None:
            folds = [([x for x in records if x[0] != w], [x for x in records if x[0] == w]) for w in worlds]
        else:
            folds = [(records, test)]
        for train, held_out in folds:
            for advisor, regret, gain, scenario in fold(train, held_out, candidates):
                results[advisor].append((regret, gain, scenario))
        print(f"{'advisor':8} {'scenario':8} {'n':>5} {'regret':>7}  gain over the rules [95 %]")
        for advisor in ["rules", "table", "knn", "gbm", "oracle"]:
            for scenario in ["static", "dynamic", "all"]:
                rows = [v for v in results[advisor] if scenario == "all" or v[2] == scenario]
                if not rows:
                    continue
                regret = np.array([v[0] for v in rows])
                gain = np.array([v[1] for v in rows])
                half = 1.96 * gain.std() / math.sqrt(len(gain))
                print(f"{advisor:8} {scenario:8} {len(rows):5d} {regret.mean():7.2f}  "
                      f"{gain.mean():+6.2f} [{gain.mean() - half:+.2f}, {gain.mean() + half:+.2f}]")


if __name__ == "__main__":
    main()
