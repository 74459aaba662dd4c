#!/usr/bin/env bash
# Before/after benchmark of a change: builds the update and transport benches of commit BASE
# (in a git worktree) and of the checkout, then runs them alternately, ROUNDS times (2), on this
# machine. Both sides need a quiet machine: PAUSE="PID ..." names background processes (training
# runs) to stop with SIGSTOP once the builds are done, and to continue when the script exits.
# Usage: [ROUNDS=2] [PAUSE="PID ..."] bash deploy/bench-compare.sh BASE > compare.log
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
base="${1:?usage: bench-compare.sh BASE_COMMIT}"
bash deploy/setup.sh >&2
root="$(pwd)"
work="$(mktemp -d)"
git worktree add --detach "$work/before" "$base" >&2
ln -s "$root/third_party" "$work/before/third_party"
build() { # $1: checkout, $2: where the bench binaries go
    (cd "$1" && CARGO_TARGET_DIR="$root/target" cargo bench -q -p awet-learner --no-run >&2)
    # The two checkouts share one target directory: regenerate the wire code each time.
    touch "$1/proto/proto/awet.proto"
    mkdir -p "$2"
    for b in update transport; do cp "$(ls -t "$root"/target/release/deps/$b-* | grep -v '\.d$' | head -1)" "$2/$b"; done
}
touch "$work/before/proto/proto/awet.proto"
build "$work/before" "$work/bin-before"
touch proto/proto/awet.proto
build "$root" "$work/bin-after"
export LD_LIBRARY_PATH="$root/third_party/mujoco/lib"
if [ -n "${PAUSE:-}" ]; then
    # shellcheck disable=SC2086
    trap 'kill -CONT $PAUSE 2>/dev/null || true' EXIT
    # shellcheck disable=SC2086
    kill -STOP $PAUSE
fi
echo "# $(date -u +%FT%TZ), $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs); before $base, after $(git rev-parse --short HEAD)"
for round in $(seq "${ROUNDS:-2}"); do
    for side in before after; do
        dir="$root/learner"; [ "$side" = before ] && dir="$work/before/learner"
        echo "## round $round $side update"; (cd "$dir" && "$work/bin-$side/update" --bench 2>/dev/null)
        echo "## round $round $side transport"; (cd "$dir" && "$work/bin-$side/transport" --bench 2>/dev/null)
    done
done
git worktree remove --force "$work/before" >&2
