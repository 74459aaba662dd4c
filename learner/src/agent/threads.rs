//! The update's second thread: one helper kept for the process, and how many threads an update
//! may use.

use crate::fpu::FlushDenormals;

/// Runs `side` on the update helper thread and `main` on this one, and returns both results
/// (a panic on the helper goes on here). The helper is one thread kept for the whole process
/// (starting a thread per call cost about 50 µs, three times per update); it flushes subnormals
/// as the update's own thread does ([`FlushDenormals`]), so both compute alike.
pub(super) fn side_by_side<A, B: Send>(side: impl FnOnce() -> B + Send, main: impl FnOnce() -> A) -> (A, B) {
    let mut out = None;
    let a = helper().in_place_scope(|sc| {
        let out = &mut out;
        sc.spawn(move |_| {
            let _ftz = FlushDenormals::new();
            *out = Some(side());
        });
        main()
    });
    // The scope returns once the spawned job has run; it re-raises the job's panic instead.
    (a, out.expect("the helper ran the job"))
}

/// Runs `first` and `second` side by side when `two_threads` ([`side_by_side`], `second` on the
/// helper), or in turn, `first` first; the results are the same either way.
pub(super) fn both<A, B: Send>(two_threads: bool, first: impl FnOnce() -> A, second: impl FnOnce() -> B + Send) -> (A, B) {
    if two_threads {
        side_by_side(second, first)
    } else {
        let a = first();
        (a, second())
    }
}

/// The one helper thread of [`side_by_side`], started on first use.
fn helper() -> &'static rayon::ThreadPool {
    static HELPER: std::sync::OnceLock<rayon::ThreadPool> = std::sync::OnceLock::new();
    HELPER.get_or_init(|| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .thread_name(|_| "awet-update-helper".into())
            .build()
            .unwrap_or_else(|e| panic!("cannot start the update helper thread: {e}"))
    })
}

/// Threads an update may use (1 or 2): on two, the twin critics' forward and backward passes,
/// and the two halves of the target actor's pass and of the actor step, run side by side.
/// Results do not depend on it: each critic's and each half's arithmetic is the same.
static UPDATE_THREADS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

/// Sets the threads each agent built from now on uses for its updates (clamped to 1..=2);
/// until set, 2 where the machine has at least 2 cores.
pub fn set_update_threads(n: usize) {
    UPDATE_THREADS.store(n.clamp(1, 2), std::sync::atomic::Ordering::Relaxed);
}

pub(super) fn update_threads() -> usize {
    match UPDATE_THREADS.load(std::sync::atomic::Ordering::Relaxed) {
        0 => std::thread::available_parallelism().map_or(1, |n| n.get().min(2)),
        n => n,
    }
}
