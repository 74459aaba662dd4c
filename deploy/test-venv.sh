#!/usr/bin/env bash
# Makes (once) and caches the Python venv the test suite compares against: Gymnasium's own
# environments on the same MuJoCo. Prints the venv's python on stdout. Safe to call from
# parallel tests: a lock serializes the first build.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${AWET_TEST_VENV:-$root/.venv-test}"
requirements="$root/tests/python/requirements.txt"
stamp="$venv/.complete-$(sha256sum "$requirements" | cut -c1-16)"

exec 9>"$root/.venv-test.lock"
flock 9
if [[ ! -f "$stamp" ]]; then
  echo "test-venv: creating $venv (once)" >&2
  rm -rf "$venv"
  python3 -m venv "$venv"
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$requirements" >&2
  touch "$stamp"
fi
echo "$venv/bin/python"
