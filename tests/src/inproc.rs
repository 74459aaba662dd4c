//! The same learner and actors as [`crate::procs`], as threads of the test process:
//! `awet_learner::service::run` and `awet_actor::run::join`, with the real gRPC server, shared
//! memory and MuJoCo.

use std::path::Path;
use std::thread::JoinHandle;
use std::time::Duration;

use awet_common::shutdown::Shutdown;
use awet_actor::run::{join, Kind, Summary};
use awet_learner::config::Config;
use awet_learner::service;
use awet_learner::report::Report;

/// A learner running on its own thread.
#[derive(Debug)]
pub struct Learner {
    pub url: String,
    thread: JoinHandle<Result<Report, String>>,
}

impl Learner {
    /// Waits for the run to end, at most `limit` (then fails; the thread is left behind).
    pub fn finish(self, limit: Duration) -> Result<Report, String> {
        join_within(self.thread, limit, "the learner")
    }
}

/// Joins `thread` if it ends within `limit`; a thread still running then is an error, so a
/// stalled run fails its test instead of hanging the suite.
pub fn join_within<T>(thread: JoinHandle<Result<T, String>>, limit: Duration, what: &str) -> Result<T, String> {
    let deadline = std::time::Instant::now() + limit;
    while !thread.is_finished() {
        if std::time::Instant::now() > deadline {
            return Err(format!("{what} was still running after {:.0} s", limit.as_secs_f64()));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    thread.join().unwrap_or_else(|_| Err(format!("{what} panicked")))
}

/// Starts a learner service on a free port with `overrides` (config paths from the repository
/// root); returns once it serves.
pub fn learner(config: &str, run_dir: &Path, overrides: &[&str]) -> Learner {
    let root = crate::repo_root();
    let path = root.join(config);
    let probe = Config::load(&path, &[]).unwrap_or_else(|e| panic!("{e}"));
    let demos = root.join(&probe.demos.path);
    let mut all = vec!["actors.local=0".to_owned(), "service.listen=\"127.0.0.1:0\"".to_owned(), format!("demos.path=\"{}\"", demos.display())];
    all.extend(overrides.iter().map(|s| s.to_string()));
    let cfg = Config::load(&path, &all).unwrap_or_else(|e| panic!("{e}"));
    verbose_logs();
    let dir = run_dir.to_owned();
    let thread = std::thread::Builder::new()
        .name("learner".into())
        .spawn(move || service::run(&cfg, &dir, false, &Shutdown::new()).map_err(|e| e.to_string()))
        .expect("learner thread");
    // The address the learner writes once it serves (bounded poll).
    let start = std::time::Instant::now();
    let addr = loop {
        if let Ok(text) = std::fs::read_to_string(run_dir.join("address")) {
            break text.trim().to_owned();
        }
        assert!(!thread.is_finished(), "the learner ended before it served");
        assert!(start.elapsed() < Duration::from_secs(120), "the learner did not start serving within 120 s");
        std::thread::sleep(Duration::from_millis(20));
    };
    Learner { url: format!("http://{addr}"), thread }
}

/// Starts an actor on its own thread; it runs until the learner finishes.
pub fn actor(id: u32, url: &str, transport: &str) -> JoinHandle<Result<Summary, String>> {
    let kind = match transport {
        "shm" => Kind::Shm,
        "grpc" => Kind::Grpc,
        other => panic!("unknown transport {other}"),
    };
    let url = url.to_owned();
    std::thread::Builder::new()
        .name(format!("actor {id}"))
        .spawn(move || join(&url.as_str().into(), id, kind, None, Duration::from_secs(120), &Shutdown::new()))
        .expect("actor thread")
}

/// With `AWET_TEST_VERBOSE` set, the learner's and actors' logs go to stderr.
fn verbose_logs() {
    if std::env::var_os("AWET_TEST_VERBOSE").is_some() {
        awet_common::cli::init_logs(awet_common::cli::LogFormat::Human);
    }
}
