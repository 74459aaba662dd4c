//! Real learner and actor processes for the service tests: started from the workspace's built
//! binaries (`cargo build --bins`, which `deploy/test.sh` runs first), their stderr collected,
//! their results read back.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// A workspace binary built in the profile the tests run in.
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    // target/<profile>/deps/<test> → target/<profile>/<name>
    let dir = exe.parent().and_then(Path::parent).expect("target profile directory");
    let path = dir.join(name);
    assert!(path.exists(), "{} is missing: build the binaries first (cargo build --workspace --bins, as deploy/test.sh does)", path.display());
    path
}

/// A child process whose stderr is collected line by line.
#[derive(Debug)]
pub struct Proc {
    pub child: Child,
    pub stderr: Arc<Mutex<Vec<String>>>,
    pub name: String,
}

impl Proc {
    pub fn spawn(name: &str, mut cmd: Command) -> Proc {
        let mut child = cmd.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap_or_else(|e| panic!("start {name}: {e}"));
        let stderr = Arc::new(Mutex::new(Vec::new()));
        let lines = stderr.clone();
        let pipe = child.stderr.take().expect("stderr");
        let tag = name.to_owned();
        std::thread::spawn(move || {
            for line in BufReader::new(pipe).lines().map_while(Result::ok) {
                if std::env::var_os("AWET_TEST_VERBOSE").is_some() {
                    eprintln!("[{tag}] {line}");
                }
                lines.lock().expect("lines").push(line);
            }
        });
        Proc { child, stderr, name: name.to_owned() }
    }

    /// Waits for a stderr line containing `needle` and returns it.
    pub fn wait_for_line(&self, needle: &str, timeout: Duration) -> String {
        let start = Instant::now();
        loop {
            if let Some(l) = self.stderr.lock().expect("lines").iter().find(|l| l.contains(needle)) {
                return l.clone();
            }
            assert!(start.elapsed() < timeout, "{}: no line with '{needle}' within {timeout:?}; stderr:\n{}", self.name, self.log());
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    pub fn log(&self) -> String {
        self.stderr.lock().expect("lines").join("\n")
    }

    /// Waits for the exit (killing it after `timeout`) and returns (success, stdout).
    pub fn finish(mut self, timeout: Duration) -> (bool, String) {
        let start = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().expect("wait") {
                let mut out = String::new();
                if let Some(mut o) = self.child.stdout.take() {
                    use std::io::Read;
                    let _ = o.read_to_string(&mut out);
                }
                std::thread::sleep(Duration::from_millis(50));
                return (status.success(), out);
            }
            if start.elapsed() > timeout {
                let _ = self.child.kill();
                panic!("{} ran past {timeout:?}; stderr:\n{}", self.name, self.log());
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Sends it a signal by name (`INT`, `TERM`, ...).
    pub fn signal(&self, name: &str) {
        let ok = Command::new("kill").args(["-s", name, &self.child.id().to_string()]).status().is_ok_and(|s| s.success());
        assert!(ok, "kill -s {name} {} failed", self.name);
    }

    /// Kills it (SIGKILL) at once.
    pub fn kill(mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Starts a learner service on a free port with `overrides`; returns it and its URL.
pub fn learner(config: &str, run_dir: &Path, overrides: &[&str]) -> (Proc, String) {
    let root = crate::repo_root();
    let mut cmd = Command::new(bin("learner"));
    cmd.current_dir(&root).arg("--config").arg(root.join(config)).arg("--run-dir").arg(run_dir).arg("--listen").arg("127.0.0.1:0");
    cmd.args(["--set", "actors.local=0"]);
    for o in overrides {
        cmd.arg("--set").arg(o);
    }
    let p = Proc::spawn("learner", cmd);
    let addr = wait_for_address(run_dir, &p, Duration::from_secs(120));
    (p, format!("http://{addr}"))
}

/// Polls (every 20 ms, for at most `timeout`) for the address the learner writes to
/// `RUN_DIR/address` once it serves.
pub fn wait_for_address(run_dir: &Path, learner: &Proc, timeout: Duration) -> String {
    let start = Instant::now();
    loop {
        if let Ok(text) = std::fs::read_to_string(run_dir.join("address")) {
            return text.trim().to_owned();
        }
        assert!(start.elapsed() < timeout, "{}: no {}/address within {timeout:?}; stderr:\n{}", learner.name, run_dir.display(), learner.log());
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// A loopback port that was free a moment ago (bound on port 0, then released), for a learner
/// whose address must be known before it starts.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).map(|a| a.port()).expect("a free port")
}

/// Starts an actor process.
pub fn actor(id: u32, url: &str, transport: &str) -> Proc {
    let mut cmd = Command::new(bin("actor"));
    cmd.current_dir(crate::repo_root()).args(["--id", &id.to_string(), "--learner", url, "--transport", transport, "--patience", "120"]);
    Proc::spawn(&format!("actor {id} ({transport})"), cmd)
}

/// Reads a JSON file of a run directory.
pub fn read_json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}
