#!/usr/bin/env bash
# The main job, on one machine: sets up MuJoCo, builds the tools, records the task's 100
# demonstrations if they are missing, then starts the distributed service — one learner and two
# actor processes, actor 0 over shared memory (iceoryx2) and actor 1 over gRPC — trains AWET,
# shows progress (the learner's log and `awet status` every 30 s), and ends with the evaluation
# table and the run directory.
#   bash deploy/main.sh [TASK]        TASK: pendulum (default), reacher, pusher, fetch_reach
#   EPISODES=N                        the episode budget (default 100)
#   LISTEN=127.0.0.1:PORT             the learner's address (default 127.0.0.1:50051)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
task="${1:-pendulum}"
episodes="${EPISODES:-100}"
listen="${LISTEN:-127.0.0.1:50051}"
demos="demos/$task.npz"

bash deploy/setup.sh
cargo build --release -p awet-cli -p awet-learner -p awet-actor
bin=target/release

if [[ ! -f "$demos" ]]; then
  "$bin/awet" demos record --task "$task" --episodes 100 --out "$demos"
fi
"$bin/awet" demos check "$demos" --task "$task"
run="runs/$task-$(date -u +%Y%m%dT%H%M%S)"

pids=()
cleanup() { for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done; }
trap cleanup EXIT

"$bin/learner" --config "deploy/configs/$task.toml" --run-dir "$run" --listen "$listen" \
  --set actors.local=0 --set "online.episodes=$episodes" &
learner=$!
pids+=("$learner")
url="http://$listen"
"$bin/actor" --id 0 --learner "$url" --transport shm > /dev/null &
pids+=("$!")
"$bin/actor" --id 1 --learner "$url" --transport grpc > /dev/null &
pids+=("$!")

while kill -0 "$learner" 2>/dev/null; do
  sleep 30
  kill -0 "$learner" 2>/dev/null && "$bin/awet" status --learner "$url" 2>/dev/null | head -6 || true
done
wait "$learner"

echo
echo "Expert and AWET policy, the paper's evaluation (100 test episodes, seed 0):"
echo "policy       success  return"
for p in expert "$run/policy.npz"; do
  "$bin/awet" eval --task "$task" --policy "$p" --episodes 100 --seed 0 --json \
    | python3 -c 'import json,sys; r=json.load(sys.stdin); print("%-12s %6.0f%%  %.2f" % (sys.argv[1], 100*r["success_rate"], r["mean_return"]))' "$(basename "$p")"
done
echo "run directory: $run"
