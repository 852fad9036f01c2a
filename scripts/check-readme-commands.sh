#!/usr/bin/env bash
# Runs every command the README shows, from a clean clone of this checkout's
# HEAD, the slow ones in their quick form, and fails if any fails or leaves an
# untracked file in the tree. The clone always sits at the same path and
# builds into a target directory of its own beside it, kept between runs (so
# only the first run builds the dependencies cold). It must not share this
# checkout's target/: cargo records sources relative to the workspace, so it
# would take the clone's test binaries as up to date here, with the clone's
# path baked into them by env!("CARGO_MANIFEST_DIR") — they then fail once the
# clone is gone. `make flash` is left out: it needs a board on USB (its build
# half is `make firmware`); so are `make pi` (a cold cross build of 24 min on
# the 2-core VM) and `make pi-emulated` after it (~15 min under qemu;
# deploy/README.md), run on their own. Set FULL=1 to run `make
# test` and `make bench` whole;
# READMECHECK_DIR moves the clone and its target (default
# ${TMPDIR:-/tmp}/hybridnav-readme-check).
#
#   scripts/check-readme-commands.sh            # quick forms (see below)
#   FULL=1 scripts/check-readme-commands.sh     # everything in full
set -euo pipefail
src=$(git -C "$(dirname "$0")/.." rev-parse --show-toplevel)
work="${READMECHECK_DIR:-${TMPDIR:-/tmp}/hybridnav-readme-check}"
rm -rf "$work/hybridnav"
mkdir -p "$work"
git clone -q "$src" "$work/hybridnav"
cd "$work/hybridnav"
export CARGO_TARGET_DIR="$work/target"
[ -d "$src/models" ] && cp -r "$src/models" models    # the model is git-ignored; fetch-model.sh checks its hash
times=()
step() {
  local name=$1; shift
  echo "== $name: $*"
  local t0=$SECONDS
  "$@"
  times+=("$name $((SECONDS - t0)) s")
}
if [ "${FULL:-0}" = 1 ]; then
  step "make test" make test
  step "make bench" make bench
else
  # make test = lint + build + tests: the tests are CI's own run; here the
  # first two and the benches' smoke run.
  step "make test (lint, build)" make lint build
  step "make bench (smoke)" cargo test -p hybridnav-benches --benches
fi
step "make demo" make demo
step "make firmware" make firmware
step "make firmware-qemu" make firmware-qemu
step "make experiment (quick)" make experiment-quick
step "make train-dqn (quick)" make train-dqn EPISODES=20
step "make soak (quick)" make soak SOAK_MINUTES=0.3
step "make bench-llm (quick)" make bench-llm BENCH_LLM_REQUESTS=2
step "make lora (quick)" make lora LORA_EPISODES=2
left=$(git status --porcelain --untracked-files=all)
if [ -n "$left" ]; then
  echo "untracked or changed files left in the tree:" >&2
  echo "$left" >&2
  exit 1
fi
printf '%s\n' "${times[@]}"
echo "every README command passed"
