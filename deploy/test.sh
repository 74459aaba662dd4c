#!/usr/bin/env bash
# The test command: set-up (MuJoCo and the model files, once), then every test of the workspace.
# The Gymnasium parity and demo tests make and cache their Python venv on first use
# (deploy/test-venv.sh).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash deploy/setup.sh
# The service tests start the learner and actor binaries as real processes.
cargo build --workspace --bins
cargo test --workspace "$@"
