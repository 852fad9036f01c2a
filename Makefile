# hybridnav — the two commands are `make demo` and `make test` (see README.md).
# Every target installs what it needs (system packages, the model, the firmware
# toolchain) when missing, so each works on a fresh Debian machine.

SHELL := /bin/bash
.SHELLFLAGS := -eu -o pipefail -c
CARGO ?= cargo
export CARGO_BUILD_JOBS ?= 2
export CARGO_TERM_COLOR ?= never
# Where cargo puts the binaries (CARGO_TARGET_DIR when set).
BIN := $(or $(CARGO_TARGET_DIR),target)/debug

.PHONY: help deps model build test lint fmt demo bench bench-llm soak firmware firmware-qemu flash pi pi-emulated experiment experiment-quick train-dqn lora readme-check clean

help:
	@echo "make demo           simulated robot + real services + local LLM, report in out/demo/"
	@echo "make test           fmt, clippy, every test, the QEMU firmware check"
	@echo "make bench          criterion and HDR benchmarks (figures in docs/benchmarks.md)"
	@echo "make bench-llm      the model's answer time per situation through the services: SmolLM2 and a TinyLlama-shaped model, out/bench-llm.json"
	@echo "make soak           the captures through the services for SOAK_MINUTES (20), out/soak/"
	@echo "make firmware       build the STM32WB55 board binary, report flash/RAM"
	@echo "make firmware-qemu  run the firmware under QEMU, report instructions per step"
	@echo "make experiment     the paper's experiment, full profile (docs/results/; under 2 h on 2 cores)"
	@echo "make experiment-quick  its smoke profile (a minute)"
	@echo "make train-dqn      train the firmware's DQN in the simulator (EPISODES=2000)"
	@echo "make lora           distil oracle-labelled decisions into a LoRA adapter for the model, out/lora/ (LORA_EPISODES=40, LORA_HORIZON_MS, LORA_OUT; docs/lora.md)"
	@echo "make flash          flash a NUCLEO-WB55 and show its defmt log (probe-rs; needs the board)"
	@echo "make pi             cross-build the Pi 5's release binaries (aarch64, Cortex-A76) and the .deb into target/pi/"
	@echo "make pi-emulated    after make pi: the aarch64 services under qemu-aarch64 replay a capture (~15 min), out/pi-emulated/"
	@echo "make readme-check   every command above from a clean clone, quick forms"

deps:
	@scripts/install-deps.sh

model:
	@scripts/fetch-model.sh

build: deps
	$(CARGO) build --workspace --bins

lint: deps
	$(CARGO) fmt --all --check
	scripts/fmt-excluded.sh --check
	$(CARGO) clippy --workspace --all-targets -- -D warnings

fmt:
	$(CARGO) fmt --all
	scripts/fmt-excluded.sh

# Every test, the benches' smoke run (each benchmark once, small samples: see
# benches/lib.rs) and the QEMU firmware check.
test: deps model lint build
	$(CARGO) test --workspace --all-targets
	$(CARGO) test --workspace --doc
	firmware/scripts/qemu-test.sh

demo: deps model build
	$(BIN)/loadgen demo --out out/demo

# The full profile of docs/results/ (see docs/experiment.md for the command it runs).
experiment: deps model build
	$(BIN)/loadgen experiment --out out/experiment --oracle --ablations rules-delayed,no-anytime,permanent-params,no-facts,reward-labels,empty-store,no-calibration --ablation-episodes 4 --curve-episodes 60

experiment-quick: deps model build
	$(BIN)/loadgen experiment --quick --out out/experiment-quick

EPISODES ?= 2000
train-dqn: deps build
	$(BIN)/loadgen train-dqn --episodes $(EPISODES) --out out/dqn/dqn-trained.bin

# Step 8 of the advice issue: the adapter, out/lora/adapter.gguf (docs/lora.md).
LORA_EPISODES ?= 40
# The oracle's horizon, ms (empty: the firmware's 3 000), and the output folder.
LORA_HORIZON_MS ?=
LORA_OUT ?= out/lora
lora: deps model build
	BIN=$(BIN) LORA_EPISODES=$(LORA_EPISODES) LORA_HORIZON_MS=$(LORA_HORIZON_MS) LORA_OUT=$(LORA_OUT) scripts/lora.sh

readme-check:
	scripts/check-readme-commands.sh

# The serial hop drives the release serial-ingress: build it first.
bench: deps model
	$(CARGO) build --release -p serial-ingress
	$(CARGO) bench --workspace

# The model's answer time through the real services, per situation: the default
# model and a TinyLlama-1.1B-shaped one with random weights, created once into
# models/ (scripts/make-tinyllama-shape.sh). docs/benchmarks.md.
BENCH_LLM_REQUESTS ?= 20
bench-llm: deps model build
	scripts/make-tinyllama-shape.sh
	$(BIN)/loadgen bench-llm --requests $(BENCH_LLM_REQUESTS) \
	  --model smollm2-135m=models/SmolLM2-135M-Instruct.Q4_1.gguf \
	  --model tinyllama-shape=models/tinyllama-shape-q4_0.gguf --out out/bench-llm.json

# The service set under the committed captures in a loop (docs/benchmarks.md).
SOAK_MINUTES ?= 20
soak: deps model build
	$(BIN)/loadgen soak --minutes $(SOAK_MINUTES) --out out/soak

firmware:
	firmware/scripts/build-board.sh

# Flash the board and show its log (needs a NUCLEO-WB55 on USB; installs probe-rs).
flash:
	firmware/scripts/flash.sh

pi:
	scripts/build-pi.sh

pi-emulated: deps model
	scripts/pi-emulated-replay.sh

firmware-qemu:
	firmware/scripts/qemu-test.sh

clean:
	$(CARGO) clean
	rm -rf out var/prefix-cache firmware/board-wb55/target firmware/qemu/target
