//! The periodic §7 evaluations, on a thread of their own beside the updates.

use awet_common::eval::{evaluate, EvalReport};
use awet_common::mlp::MlpPolicy;
use awet_common::tasks::AnyEnv;
use tracing::info;

use crate::config::Config;
use crate::error::TrainError;
use crate::rundir::RunDir;

use super::owner::Owner;

/// A finished periodic evaluation: episodes kept and updates when its policy was taken.
pub(super) type Evaluated = Result<(u64, u64, EvalReport), TrainError>;

/// Runs the periodic §7 evaluations on a thread of their own, on a copy of the policy, so the
/// updates go on meanwhile (the single-process trainer, the paper's loop, evaluates in line;
/// the policy evaluated and the protocol are the same). Evaluations finish in the order they
/// were asked for.
pub(super) struct Evaluator {
    to: Option<std::sync::mpsc::Sender<(u64, u64, MlpPolicy)>>,
    from: std::sync::mpsc::Receiver<Evaluated>,
    /// Submitted and not yet returned, oldest first (they finish in order).
    in_flight: std::collections::VecDeque<(u64, u64, MlpPolicy)>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Evaluator {
    pub(super) fn spawn(cfg: &Config) -> Result<Evaluator, TrainError> {
        let (to, jobs) = std::sync::mpsc::channel::<(u64, u64, MlpPolicy)>();
        let (done, from) = std::sync::mpsc::channel();
        let (task, episodes, seed) = (cfg.task, cfg.eval.episodes, cfg.seed);
        let thread = std::thread::Builder::new()
            .name("evaluator".into())
            .spawn(move || {
                let mut env = match AnyEnv::new(task) {
                    Ok(env) => env,
                    Err(e) => {
                        let _ = done.send(Err(e.into()));
                        return;
                    }
                };
                for (kept, updates, mut policy) in jobs {
                    let report = evaluate(&mut env, &mut policy, episodes, seed);
                    if done.send(Ok((kept, updates, report))).is_err() {
                        return;
                    }
                }
            })
            .map_err(TrainError::Thread)?;
        Ok(Evaluator { to: Some(to), from, in_flight: std::collections::VecDeque::new(), thread: Some(thread) })
    }

    /// Queues an evaluation of `policy`, taken after `updates` updates with `kept` episodes kept.
    pub(super) fn submit(&mut self, kept: u64, updates: u64, policy: MlpPolicy) {
        // A send fails only if the thread has ended, and then it has sent its error.
        if let Some(to) = &self.to
            && to.send((kept, updates, policy.clone())).is_ok()
        {
            self.in_flight.push_back((kept, updates, policy));
        }
    }

    /// The evaluations finished since the last call.
    pub(super) fn finished(&mut self) -> Vec<Evaluated> {
        let done: Vec<Evaluated> = self.from.try_iter().collect();
        self.in_flight.drain(..done.len().min(self.in_flight.len()));
        done
    }

    /// The evaluations asked for and not yet returned (a checkpoint keeps them, and a resumed
    /// run asks for them again: an evaluation is deterministic).
    pub(super) fn in_flight(&self) -> impl Iterator<Item = &(u64, u64, MlpPolicy)> {
        self.in_flight.iter()
    }

    /// Drops the queued evaluations without waiting (a run stopped on request): the thread
    /// ends after the one it is running.
    pub(super) fn abandon(mut self) {
        self.to = None;
        self.thread = None;
    }

    /// Waits for the queued evaluations and returns them.
    pub(super) fn finish(mut self) -> Vec<Evaluated> {
        self.to = None;
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
        self.from.try_iter().collect()
    }
}

/// Writes a periodic evaluation to the run directory and the log (episode 0: the one after the
/// offline stage, which, as in the single-process trainer, does not count for
/// `first_episode_at_95`).
pub(super) fn log_eval(owner: &mut Owner, out: &mut RunDir, budget: u64, (kept, updates, report): (u64, u64, EvalReport)) -> Result<(), TrainError> {
    owner.st.last_eval = Some((report.success_rate, kept));
    owner.publish();
    if kept == 0 {
        out.eval_line(0, updates, &report)?;
        info!("after the offline stage: eval success {:.0}%, return {:.2}", 100.0 * report.success_rate, report.mean_return);
        return Ok(());
    }
    out.eval(kept as usize, updates, &report)?;
    let st = &owner.st;
    info!(
        "episode {kept}/{budget} ({} discarded by actors): eval success {:.0}%, return {:.2}; {} updates, policy v{}, max lag {}; {:.0} s",
        st.episodes_discarded,
        100.0 * report.success_rate,
        report.mean_return,
        updates,
        st.version,
        st.max_lag,
        out.elapsed()
    );
    Ok(())
}
