# The two set-up commands of README.md. Both install what they need first (scripts/setup.sh).
.PHONY: run test setup lint

FIXTURE := tests/fixtures/icl_mini

setup:
	./scripts/setup.sh

# The main job on the embedded default (a 5-frame ICL-NUIM clip committed under tests/fixtures),
# until `geogs run` exists: inspect the sequence, score Open3D's trajectory against the reference,
# fit a Gaussian map to its first frame on the GPU (lavapipe without one) and score the render.
run: setup
	cargo build --release
	./target/release/geogs dataset info $(FIXTURE)
	./target/release/geogs eval ate --ref $(FIXTURE)/gt_trajectory.log \
	    --est $(FIXTURE)/open3d_estimated_trajectory.log --align se3
	./target/release/geogs fit $(FIXTURE)/image/00000.png --depth $(FIXTURE)/depth/00000.png \
	    --intrinsics 131.25,131.25,79.875,59.875 --iters 200 --gaussians 8000 --out out/fit
	./target/release/geogs eval images --ref $(FIXTURE)/image/00000.png --est out/fit/render.png

# The whole test suite. Cross-checks against evo/scikit-image and ../shared/data must run here,
# not skip: the REQUIRE variables turn a missing reference or GPU (lavapipe counts) into a failure.
test: setup
	GEOGS_REQUIRE_CROSSCHECK=1 GEOGS_REQUIRE_GPU=1 cargo test

lint:
	cargo fmt --check
	cargo clippy --all-targets -- -D warnings
