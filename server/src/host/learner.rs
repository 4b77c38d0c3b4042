//! The background learner of an agent: a rate limiter between pushed data and gradient
//! steps at the configured update-to-data ratio.

use super::handle::{train_once, AgentHandle};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The background learner publishes weights at least this often while it catches up.
const PUBLISH_EVERY_STEPS: u64 = 8;
/// Longest a push is held back by the rate limiter.
const PUSH_THROTTLE_MAX: Duration = Duration::from_secs(30);
/// How often a held push checks the learner again.
const PUSH_THROTTLE_POLL: Duration = Duration::from_millis(5);
/// Longest the learner waits for queued pushes between two steps.
const PUSH_YIELD_MAX: Duration = Duration::from_millis(50);

impl AgentHandle {
    /// Whether the background learner is more than one round (`utd` steps) behind its
    /// target, so a push should wait.
    fn learner_behind(&self) -> bool {
        let due = self.flags.grad_steps_due.load(Ordering::Relaxed);
        let lag = due.saturating_sub(self.flags.grad_steps.load(Ordering::Relaxed));
        self.flags.background.load(Ordering::Acquire) && lag > self.config().learner.utd as u64
    }

    /// With the background learner on, holds a push while the learner is more than one
    /// round behind, so simulators cannot outrun the configured update-to-data ratio (a
    /// rate limiter, as in Reverb's `SampleToInsertRatio`). Gives up after
    /// `PUSH_THROTTLE_MAX` so a stalled learner never blocks data for good. Waits on the
    /// async runtime, so held pushes occupy no thread.
    pub async fn wait_for_learner(&self) {
        let t0 = Instant::now();
        while self.learner_behind() && t0.elapsed() < PUSH_THROTTLE_MAX {
            tokio::time::sleep(PUSH_THROTTLE_POLL).await;
        }
    }

    /// Keeps `grad_steps` at the configured update-to-data ratio of pushed env steps:
    /// `utd` steps per vector step once `learning_starts` steps are in (the same ratio as
    /// `dice demo`'s loop; [`crate::agent::grad_steps_due`]). A rate limiter in both directions: the learner sleeps
    /// when it is ahead; while it is within one round (`utd` steps) of its target, waiting
    /// pushes go first, and beyond that pushes wait one step each, which throttles the
    /// simulators until the learner catches up.
    pub(super) fn background_loop(self: Arc<Self>) {
        let mut since_publish = 0u64;
        while !self.flags.stopped.load(Ordering::Acquire) {
            let lag = if self.flags.background.load(Ordering::Acquire) && self.ready() {
                self.with_agent(|agent, _| {
                    // Turned off while this thread waited for the lock: no step after
                    // `set_background(false)` has published the weights.
                    if !self.flags.background.load(Ordering::Acquire) {
                        return Ok(0);
                    }
                    let lag = agent
                        .grad_steps_due()
                        .saturating_sub(agent.counters.grad_steps);
                    if lag > 0 {
                        train_once(agent, &self.train_record)?;
                        since_publish += 1;
                    }
                    if since_publish > 0 && (lag <= 1 || since_publish >= PUBLISH_EVERY_STEPS) {
                        self.publish(agent);
                        since_publish = 0;
                    }
                    Ok(lag.saturating_sub(1))
                })
                .unwrap_or_else(|e| {
                    tracing::warn!(agent = %self.id, "background training step failed: {e}");
                    0
                })
            } else {
                0
            };
            self.wake();
            let utd = self.config().learner.utd as u64;
            if lag > 0 && lag <= utd {
                let t0 = Instant::now();
                while self.flags.push_waiters.load(Ordering::Acquire) > 0
                    && t0.elapsed() < PUSH_YIELD_MAX
                {
                    std::thread::sleep(Duration::from_micros(100));
                }
            } else if lag == 0 {
                let (lock, cv) = &self.flags.wake;
                let guard = lock.lock().unwrap_or_else(|e| e.into_inner());
                let _ = cv.wait_timeout(guard, Duration::from_millis(20));
            }
        }
    }
}
