//! Stamps the binaries with the commit they were built from, `AWET_BUILD_COMMIT`: the checkout's
//! `HEAD` (12 hex digits), `+dirty` when the tracked files it is built from differed from it at build time, or
//! `unknown` outside a git checkout. `report.json` and `learner --version` carry it, so a run
//! says which code produced it.

use std::path::Path;
use std::process::Command;

fn git(dir: &Path, args: &[&str]) -> Option<String> {
    // No optional locks: `status` must not rewrite the index, which would look like a change.
    let out = Command::new("git").arg("--no-optional-locks").arg("-C").arg(dir).args(args).output().ok()?;
    out.status.success().then(|| String::from_utf8_lossy(&out.stdout).trim().to_owned())
}

/// Reruns this script when `path` changes (only paths that exist: cargo reruns it on every
/// build for one that does not).
fn watch(path: &Path) {
    if path.exists() {
        println!("cargo:rerun-if-changed={}", path.display());
    }
}

fn main() {
    let here = Path::new(env!("CARGO_MANIFEST_DIR"));
    // What the binaries are built from (this crate, its workspace crates and manifests): an
    // edit there reruns this script, so `+dirty` is not left stale by a rebuild after an edit.
    const SOURCES: [&str; 6] = [".", "../common", "../proto", "../Cargo.toml", "../Cargo.lock", "../.cargo"];
    for src in SOURCES {
        watch(&here.join(src));
    }
    let commit = match git(here, &["rev-parse", "--short=12", "HEAD"]) {
        Some(rev) => {
            // A commit moves the branch (or HEAD, when detached); a checkout moves HEAD.
            for name in ["HEAD", "packed-refs"] {
                if let Some(p) = git(here, &["rev-parse", "--path-format=absolute", "--git-path", name]) {
                    watch(Path::new(&p));
                }
            }
            if let Some(branch) = git(here, &["symbolic-ref", "-q", "HEAD"]) {
                if let Some(p) = git(here, &["rev-parse", "--path-format=absolute", "--git-path", &branch]) {
                    // And its folder: a branch whose ref is packed has no file of its own until
                    // the next commit writes one, which a watch on the file alone would miss.
                    watch(Path::new(&p));
                    if let Some(dir) = Path::new(&p).parent() {
                        watch(dir);
                    }
                }
            }
            let dirty = git(here, &[&["status", "--porcelain", "--untracked-files=no", "--"][..], &SOURCES[..]].concat()).is_some_and(|s| !s.is_empty());
            if dirty { format!("{rev}+dirty") } else { rev }
        }
        None => "unknown".to_owned(),
    };
    println!("cargo:rustc-env=AWET_BUILD_COMMIT={commit}");
}
