# The two set-up commands of README.md. Both install what they need first (scripts/setup.sh).
.PHONY: run test setup lint

setup:
	./scripts/setup.sh

# The main job on the embedded default: `geogs demo` starts the server in-process, streams the
# bundled 60-frame ICL-NUIM sample (tests/fixtures/icl_livingroom1_60) over gRPC with the
# CPU-friendly preset, on the GPU (lavapipe without one), and fetches the trajectory, a novel
# view, map.ply and log.mcap over REST into geogs-out/, printing ATE, PSNR and timings.
run: setup
	cargo build --release
	./target/release/geogs demo --preset fast --out geogs-out

# The whole test suite. Cross-checks against evo/scikit-image and ../shared/data must run here,
# not skip: the REQUIRE variables turn a missing reference or GPU (lavapipe counts) into a failure.
# Ends with one line naming what was skipped (e.g. the real-data tests on a clone without
# ../shared beside it; CI sets GEOGS_REQUIRE_SHARED_DATA=1 so they fail there instead).
# Prints the build's time and each test binary's (scripts/test_times.sh) at the end.
test: setup
	@mkdir -p target && rm -f target/skipped.txt
	@t0=$$(date +%s); cargo test --no-run && echo $$(( $$(date +%s) - t0 )) > target/build-seconds
	GEOGS_SKIP_LOG=$(CURDIR)/target/skipped.txt GEOGS_REQUIRE_CROSSCHECK=1 GEOGS_REQUIRE_GPU=1 bash -o pipefail -c 'cargo test 2>&1 | tee target/test-output.log' || { scripts/test_times.sh target/test-output.log $$(cat target/build-seconds); exit 1; }
	@scripts/test_times.sh target/test-output.log $$(cat target/build-seconds)
	@scripts/skip_summary.sh target/skipped.txt

lint:
	cargo fmt --check
	cargo clippy --all-targets -- -D warnings
