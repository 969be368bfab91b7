#!/usr/bin/env bash
# The project's test command (the README's). Runs every test of the
# workspace in the dev profile. Build artifacts go to CARGO_TARGET_DIR when
# set (CI points it at a cache outside the clone).
set -euo pipefail
cd "$(dirname "$0")/.."
cargo test --workspace --locked
