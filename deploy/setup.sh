#!/usr/bin/env bash
# Fetches MuJoCo 3.17.0 and the Gymnasium model files, pinned by version and sha256, into
# third_party/ (git-ignored). Does nothing when they are already there. After it, plain
# `cargo build` and `cargo test` work: .cargo/config.toml points mujoco-rs at
# third_party/mujoco/lib and gives every binary an rpath to it.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
dest="$root/third_party"
stamp="$dest/.setup-complete-v1"

# Our Pusher model (spec §6, "Pusher's object"): Gymnasium's pusher_v5.xml with one attribute
# changed, the object's cylinder geom at density 12.73 (0.01 kg instead of 7.85 mg). Derived
# from the wheel's file, and again whenever it is missing.
derive_pusher() {
  python3 - "$1/gymnasium/pusher_v5.xml" "$1/awet/pusher_v5_restored.xml" <<'PY'
import pathlib, sys

src, dst = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
old = '<geom rgba="1 1 1 1" type="cylinder" size="0.05 0.05 0.05" density="0.01" contype="1" conaffinity="0"/>'
new = old.replace('density="0.01"', 'density="12.73"')
text = src.read_text()
if text.count(old) != 1:
    sys.exit(f"deploy/setup.sh: {src} does not hold the object's cylinder geom exactly once")
dst.parent.mkdir(parents=True, exist_ok=True)
tmp = dst.with_suffix(".partial")
tmp.write_text(text.replace(old, new))
tmp.rename(dst)
PY
}

if [[ -f "$stamp" ]]; then
  [[ -f "$dest/assets/awet/pusher_v5_restored.xml" ]] || derive_pusher "$dest/assets"
  exit 0
fi

# name, file, sha256 of the wheel on PyPI.
wheels=(
  "mujoco==3.17.0 mujoco-3.17.0-cp311-cp311-manylinux_2_27_x86_64.manylinux_2_28_x86_64.whl d66928d86a2d1b601bbaa4dc11db50214d17d5301bb8afd84721313b67ff0874"
  "gymnasium==1.4.0 gymnasium-1.4.0-py3-none-any.whl 1cb947c59e7c72d8eabb2c2274c00cd20948e69f8452a9ef4092223be24fdf0e"
  "gymnasium-robotics==1.4.2 gymnasium_robotics-1.4.2-py3-none-any.whl a1743530431cb377e6b3b956d284bc96436fc68bac1648ef205054c178e7dc4b"
)

if [[ "$(uname -s)-$(uname -m)" != "Linux-x86_64" ]]; then
  echo "deploy/setup.sh: only Linux x86_64 is supported (this is $(uname -s)-$(uname -m))" >&2
  exit 1
fi
command -v python3 >/dev/null || { echo "deploy/setup.sh: python3 with pip is needed to fetch the wheels" >&2; exit 1; }

work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

for entry in "${wheels[@]}"; do
  read -r spec file sha <<<"$entry"
  echo "setup: fetching $spec" >&2
  # The mujoco wheel is only a carrier for libmujoco.so: ask for one fixed platform build so the
  # file (and its hash) do not depend on the local Python.
  python3 -m pip download --quiet --no-deps --only-binary=:all: --python-version 3.11 \
    --platform manylinux_2_28_x86_64 --dest "$work" "$spec"
  got="$(sha256sum "$work/$file" | cut -d' ' -f1)"
  if [[ "$got" != "$sha" ]]; then
    echo "deploy/setup.sh: sha256 mismatch for $file: expected $sha, got $got" >&2
    exit 1
  fi
done

rm -rf "$dest.partial"
mkdir -p "$dest.partial/mujoco/lib" "$dest.partial/assets"
python3 - "$work" "$dest.partial" <<'PY'
import pathlib, shutil, sys, zipfile

work, out = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])

def extract(wheel, prefix, target):
    """Copies the members of `wheel` under `prefix` into `target`, keeping their relative paths."""
    with zipfile.ZipFile(next(work.glob(wheel))) as z:
        members = [m for m in z.namelist() if m.startswith(prefix) and not m.endswith("/")]
        if not members:
            sys.exit(f"deploy/setup.sh: {wheel} has nothing under {prefix}")
        for m in members:
            path = target / m[len(prefix):]
            path.parent.mkdir(parents=True, exist_ok=True)
            with z.open(m) as src, open(path, "wb") as dst:
                shutil.copyfileobj(src, dst)

extract("mujoco-3.17.0-*.whl", "mujoco/libmujoco.so.3.17.0", out / "mujoco/lib/libmujoco.so.3.17.0")
extract("gymnasium-1.4.0-*.whl", "gymnasium/envs/mujoco/assets/", out / "assets/gymnasium")
extract("gymnasium_robotics-1.4.2-*.whl", "gymnasium_robotics/envs/assets/fetch/", out / "assets/fetch")
extract("gymnasium_robotics-1.4.2-*.whl", "gymnasium_robotics/envs/assets/stls/fetch/", out / "assets/stls/fetch")
extract("gymnasium_robotics-1.4.2-*.whl", "gymnasium_robotics/envs/assets/textures/", out / "assets/textures")
PY
ln -s libmujoco.so.3.17.0 "$dest.partial/mujoco/lib/libmujoco.so"
derive_pusher "$dest.partial/assets"
rm -rf "$dest"
mv "$dest.partial" "$dest"
touch "$stamp"
echo "setup: MuJoCo 3.17.0 and the model files are in $dest" >&2
