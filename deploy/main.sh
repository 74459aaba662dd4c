#!/usr/bin/env bash
# The main job, on one machine: sets up MuJoCo, builds the tools, records the task's 100
# demonstrations if they are missing, trains AWET with the single-process trainer and prints
# the evaluation and the run directory. (The distributed learner/actor service is not built
# yet; see the README's status.)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
task="${1:-pendulum}"
episodes="${EPISODES:-300}"
demos="demos/$task.npz"

bash deploy/setup.sh
cargo build --release -p awet-cli -p awet-learner
awet=target/release/awet

if [[ ! -f "$demos" ]]; then
  "$awet" demos record --task "$task" --episodes 100 --out "$demos"
fi
"$awet" demos check "$demos" --task "$task"
"$awet" eval --task "$task" --policy expert --episodes 100 --seed 0
run="runs/$task-$(date -u +%Y%m%dT%H%M%S)"
target/release/learner --config "deploy/configs/$task.toml" --run-dir "$run" --set "online.episodes=$episodes"
echo "AWET policy, the paper's evaluation (100 test episodes):"
"$awet" eval --task "$task" --policy "$run/policy.npz" --episodes 100 --seed 0
echo "run directory: $run"
