#!/usr/bin/env bash
# Update-time benchmark, all in one run on this machine: our AWET-TD3 and plain TD3 updates
# (burn, flex CPU backend) beside Stable-Baselines3's TD3 update (PyTorch CPU, same networks,
# batch and thread count). Set-up included (deploy/bench-venv.sh installs SB3 and PyTorch once).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash deploy/setup.sh
python="$(bash deploy/bench-venv.sh)"
threads="${THREADS:-2}"
echo "# $(date -u +%FT%TZ), $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)"
"$python" learner/benches/sb3_td3_update.py "$threads"
cargo bench -q -p awet-learner --bench update 2>/dev/null
"$python" learner/benches/sb3_td3_update.py "$threads"
# Paired rounds: SB3's TD3 update and ours (plain TD3), 100 updates each, one right after the
# other, ROUNDS times (5); each round's ratio is SB3's median over ours (same thread count), so a
# slow spell of this shared machine falls on both sides of a pair.
cargo bench -q -p awet-learner --bench update --no-run 2>/dev/null
rounds=()
for round in $(seq "${ROUNDS:-5}"); do
    sb3="$("$python" learner/benches/sb3_td3_update.py "$threads" 100)"
    ours="$(UPDATES=100 VARIANTS=td3 cargo bench -q -p awet-learner --bench update 2>/dev/null | grep "\"threads\": $threads")"
    rounds+=("$("$python" -c 'import json, sys; s, o = json.loads(sys.argv[1]), json.loads(sys.argv[2]); print(json.dumps({"round": int(sys.argv[3]), "sb3_ms": s["ms_per_update"], "ours_ms": o["ms_per_update"], "ratio": round(s["ms_per_update"] / o["ms_per_update"], 2)}))' "$sb3" "$ours" "$round")")
    echo "${rounds[-1]}"
done
printf '%s\n' "${rounds[@]}" | "$python" -c 'import json, statistics, sys; r = [json.loads(l)["ratio"] for l in sys.stdin]; print(json.dumps({"paired_rounds": len(r), "median_ratio": statistics.median(r), "min_ratio": min(r), "max_ratio": max(r)}))'
