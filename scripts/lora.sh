#!/usr/bin/env bash
# Step 8 of the advice issue (docs/lora.md): distils oracle-labelled decisions
# into a LoRA adapter for the default model, out/lora/adapter.gguf.
#
# 1. Decisions: the rules-advised Q-learning and DQN robots on the experiment's
#    five training maps (never its measured ones), both scenarios, every
#    trigger labelled by the oracle (`loadgen sim --oracle --decisions`) over
#    LORA_HORIZON_MS (the firmware's 3 s when unset).
#    Four maps train; barn_241 is held out for validation.
# 2. `lora` rebuilds each prompt, reads the model's last-layer activations
#    out of llama.cpp, trains the adapter (candle) and writes it with a report
#    (out/lora/report.json: the held-out map's acceptable share and regret,
#    base model vs adapted vs rules, per situation).
#
# The decisions are deterministic for a given commit (fixed seeds, rules only);
# the training is not bit for bit (candle's threaded sums: held-out regret
# 1.02–1.03 between re-runs on the same features). LORA_EPISODES (40) measured
# episodes per map, scenario and method. Runs alone: ~15 min on two cores.
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${BIN:-target/debug}
out=${LORA_OUT:-out/lora}
episodes=${LORA_EPISODES:-40}
# The oracle's horizon, ms (the firmware's 3 000 by default); a longer one
# judges an answer by more of what follows it (docs/lora.md, *At a 12 s horizon*).
horizon=${LORA_HORIZON_MS:-}
maps=(barn_1 barn_61 barn_121 barn_181 barn_241)
held_out=barn_241
mkdir -p "$out/decisions" "$out/tables"
train=() validation=()
for map in "${maps[@]}"; do
  for scenario in static dynamic; do
    for method in q-rules dqn-rules; do
      f="$out/decisions/$method-$scenario-$map.jsonl"
      if [ ! -s "$f" ]; then
        echo "lora: decisions of $method, $scenario, $map"
        extra=()
        [ -n "$horizon" ] && extra+=(--horizon-ms "$horizon")
        # Q-learning as the experiment trains it: 2000 episodes over 5 maps.
        [ "$method" = q-rules ] && extra+=(--train-episodes 400 --q-table "$out/tables/$scenario-$map.bin")
        "$bin/loadgen" sim --map "loadgen/maps/barn-dev/$map.yaml" --method "$method" --scenario "$scenario" \
          --episodes "$episodes" --seed 7000 --oracle --decisions "$f.part" "${extra[@]}" >/dev/null
        mv "$f.part" "$f"
      fi
      if [ "$map" = "$held_out" ]; then validation+=("$f"); else train+=("$f"); fi
    done
  done
done
join() { local IFS=,; echo "$*"; }
"$bin/lora" --train "$(join "${train[@]}")" --validation "$(join "${validation[@]}")" \
  --out "$out/adapter.gguf" --report "$out/report.json" --cache "$out/features.json"
