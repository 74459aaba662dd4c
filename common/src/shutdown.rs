//! A stop request shared by every part of a process: SIGINT or SIGTERM (or a test, or the code
//! that owns the process) triggers it; the learner's and the actor's loops watch it and stop
//! cleanly. Cloning shares it.
//!
//! ```text
//! signal thread ──trigger()──▶ Shutdown ──is_triggered() / wait().await──▶ loops, servers
//! ```

use std::sync::Arc;

use tokio::sync::watch;

/// A stop request that can be triggered once and watched from sync and async code.
#[derive(Debug, Clone)]
pub struct Shutdown {
    tx: Arc<watch::Sender<bool>>,
}

impl Default for Shutdown {
    fn default() -> Self {
        Shutdown::new()
    }
}

impl Shutdown {
    /// A stop request nobody has made yet.
    pub fn new() -> Shutdown {
        let (tx, _) = watch::channel(false);
        Shutdown { tx: Arc::new(tx) }
    }

    /// Requests the stop (idempotent).
    pub fn trigger(&self) {
        self.tx.send_replace(true);
    }

    /// Whether the stop was requested.
    pub fn is_triggered(&self) -> bool {
        *self.tx.borrow()
    }

    /// Completes once the stop is requested.
    pub async fn wait(&self) {
        let mut rx = self.tx.subscribe();
        // The sender lives as long as `self`, so this ends only when the flag is set.
        let _ = rx.wait_for(|&stop| stop).await;
    }

    /// A stop request triggered by the process's first SIGINT or SIGTERM; `on_signal` hears
    /// the signal's name. A second signal ends the process at once (exit code 130), for a user
    /// who does not want to wait for the clean stop. SIGUSR1 requests the same stop and never
    /// ends the process at once, however often it comes: it is the signal `awet experiment` has
    /// the kernel send its learners when it dies (once per thread of it that ends).
    pub fn on_signals(on_signal: impl Fn(&str) + Send + 'static) -> std::io::Result<Shutdown> {
        use tokio::signal::unix::{signal, SignalKind};
        let shutdown = Shutdown::new();
        let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
        // The handlers are installed here, before this returns, so no early signal is missed.
        let (mut int, mut term, mut usr1) =
            runtime.block_on(async { Ok::<_, std::io::Error>((signal(SignalKind::interrupt())?, signal(SignalKind::terminate())?, signal(SignalKind::user_defined1())?)) })?;
        let stop = shutdown.clone();
        std::thread::Builder::new().name("signals".into()).spawn(move || {
            runtime.block_on(async move {
                let mut seen = 0;
                loop {
                    let name = tokio::select! {
                        _ = int.recv() => "SIGINT",
                        _ = term.recv() => "SIGTERM",
                        _ = usr1.recv() => {
                            if !stop.is_triggered() {
                                on_signal("SIGUSR1 (the parent process is gone)");
                            }
                            stop.trigger();
                            continue;
                        }
                    };
                    seen += 1;
                    if seen > 1 {
                        on_signal(&format!("{name} again: stopping now"));
                        std::process::exit(130);
                    }
                    on_signal(name);
                    stop.trigger();
                }
            });
        })?;
        Ok(shutdown)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Clones share the request, sync readers and async waiters both see it.
    #[test]
    fn trigger_reaches_every_clone_and_waiter() {
        let s = Shutdown::new();
        let c = s.clone();
        assert!(!c.is_triggered());
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().expect("runtime");
        let waiter = rt.spawn({
            let c = c.clone();
            async move { c.wait().await }
        });
        s.trigger();
        s.trigger();
        assert!(c.is_triggered());
        rt.block_on(async { tokio::time::timeout(std::time::Duration::from_secs(5), waiter).await }).expect("the waiter woke").expect("joined");
        // A waiter that starts after the trigger completes at once.
        rt.block_on(async { tokio::time::timeout(std::time::Duration::from_secs(5), c.wait()).await }).expect("completes at once");
    }
}
