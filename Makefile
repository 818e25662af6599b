# gen2act: the two commands of the README are `make demo` and `make test`.
# Builds go to a persistent folder outside the clone so repeated runs (and CI) reuse them.
CARGO_TARGET_DIR ?= $(HOME)/.cache/gen2act/target
export CARGO_TARGET_DIR
# The MuJoCo library that scripts/setup.sh installs, in one place for every clone: the
# mujoco-rs build script reruns when this value changes, so a folder inside each clone
# would rebuild it and everything above it in the shared target folder at each new clone.
# The version is setup.sh's, so that the folder's name cannot drift from what it holds.
MUJOCO_VERSION := $(shell sed -n 's/^MUJOCO_VERSION="\(.*\)"$$/\1/p' scripts/setup.sh)
MUJOCO_DYNAMIC_LINK_DIR ?= $(HOME)/.cache/gen2act/mujoco-$(MUJOCO_VERSION)/lib
export MUJOCO_DYNAMIC_LINK_DIR
CARGO ?= cargo

.PHONY: setup build run run-full demo test test-backends lint bench fuzz fuzz-seeds soak

setup:
	@scripts/setup.sh

build: setup
	$(CARGO) build --release --bin g2a

## The main job: the whole pipeline on a local cluster, then the report (out/run).
run: build
	$(CARGO_TARGET_DIR)/release/g2a run examples/tabletop.toml --out out/run

## The main job at a larger budget (8,000 steps a policy, about 70 minutes on 2 cores; out/full).
run-full: build
	$(CARGO_TARGET_DIR)/release/g2a run examples/tabletop_full.toml --out out/full

## The simulator's showcase: record demonstrations of every task and write previews (out/demo).
demo: build
	$(CARGO_TARGET_DIR)/release/g2a demo --out out/demo

## The test suite (nextest when installed, cargo test otherwise).
test: setup
	@if $(CARGO) nextest --version >/dev/null 2>&1; then \
		$(CARGO) nextest run --workspace --features gen2act/faults --no-fail-fast; \
	else \
		echo "cargo-nextest not found; using cargo test"; \
		$(CARGO) test --workspace --features gen2act/faults --no-fail-fast; \
	fi

## The trainer's other CPU backends against flex (CI runs both): burn's ndarray (pure Rust),
## and LibTorch from PyPI's torch wheel (scripts/libtorch.sh downloads it once, 0.9 GB).
test-backends: setup
	$(CARGO) nextest run -p trainer --features ndarray -E 'test(ndarray)'
	libtorch="$$(scripts/libtorch.sh)" && LIBTORCH="$$libtorch" LD_LIBRARY_PATH="$$libtorch/lib" \
		$(CARGO) nextest run -p trainer --features tch -E 'test(libtorch)'

lint: setup
	$(CARGO) fmt --all -- --check
	$(CARGO) clippy --workspace --all-targets --features gen2act/faults -- -D warnings

## Figures for the README.
bench: build
	$(CARGO_TARGET_DIR)/release/g2a bench sim
	$(CARGO_TARGET_DIR)/release/g2a bench expert --seeds 100
	$(CARGO_TARGET_DIR)/release/g2a bench eval --episodes 3

## The nemesis for a given time (SOAK_SECS, default 600): pipelines of 1,018 tasks, one after
## the other, while workers and the coordinator are killed, frozen and restarted; prints the figures.
SOAK_SECS ?= 600
soak: setup
	G2A_SOAK_SECS=$(SOAK_SECS) $(CARGO) nextest run --features gen2act/faults --test nemesis --no-capture

## Fuzzing with cargo-fuzz (libFuzzer; needs a nightly toolchain, and installs cargo-fuzz
## from crates.io when missing): every target of fuzz/ for FUZZ_SECS seconds each, from the
## seeds the tests write. `make fuzz FUZZ_SECS=3600 FUZZ_TARGETS=wire` runs one for an hour;
## a crash lands in fuzz/artifacts/TARGET/ and stops the run.
FUZZ_SECS ?= 60
FUZZ_TARGETS ?= wire spec task_id episode pair png
fuzz-seeds: setup
	mkdir -p fuzz/corpus/spec
	cp examples/*.toml fuzz/corpus/spec/
	G2A_FUZZ_SEEDS=$(CURDIR)/fuzz/corpus $(CARGO) nextest run --workspace -E \
		'test(every_sample_message_decodes_to_what_was_encoded) | test(episode_round_trips_through_mcap) | test(a_recorded_episode_replays_to_the_same_tracks_and_a_tampered_one_is_refused)'
	mkdir -p fuzz/corpus/task_id && printf 'tabletop@1/eval/3' > fuzz/corpus/task_id/seed

fuzz: fuzz-seeds
	@$(CARGO) fuzz --version >/dev/null 2>&1 || $(CARGO) install cargo-fuzz --locked
	cd fuzz && for t in $(FUZZ_TARGETS); do \
		env -u CARGO_TARGET_DIR $(CARGO) +nightly fuzz run -O $$t corpus/$$t -- -max_total_time=$(FUZZ_SECS) || exit 1; \
	done
