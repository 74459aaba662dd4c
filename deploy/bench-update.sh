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
