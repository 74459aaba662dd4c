#!/usr/bin/env bash
# The main job, on one machine. Today (Foundation stage) it sets up MuJoCo, builds the tools,
# records the default task's 100 demonstrations if they are missing, and evaluates the scripted
# expert with the paper's protocol. The learner and actor processes that train on these demos
# are not built yet (see the README's status).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
task="${1:-reacher}"
demos="demos/$task.npz"

bash deploy/setup.sh
cargo build --release -p awet-cli
awet=target/release/awet

if [[ ! -f "$demos" ]]; then
  "$awet" demos record --task "$task" --episodes 100 --out "$demos"
fi
"$awet" demos check "$demos" --task "$task"
"$awet" eval --task "$task" --policy expert --episodes 100 --seed 0
