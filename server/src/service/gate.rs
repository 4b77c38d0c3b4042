//! Admission: whether the server takes work now (loading, serving, draining) and how much
//! is in flight (so SIGTERM can wait for it). Per-agent quotas are the hosting layer's
//! (`host::quota`).

use std::sync::atomic::{AtomicU8, AtomicUsize, Ordering};
use std::sync::Arc;
use tokio::sync::Notify;
use tonic::Status;

const LOADING: u8 = 0;
const SERVING: u8 = 1;
const DRAINING: u8 = 2;

/// The server's phase and in-flight work.
#[derive(Debug)]
pub struct Gate {
    phase: AtomicU8,
    in_flight: AtomicUsize,
    idle: Notify,
    drain: tokio::sync::watch::Sender<bool>,
}

impl Default for Gate {
    fn default() -> Self {
        Self {
            phase: AtomicU8::new(LOADING),
            in_flight: AtomicUsize::new(0),
            idle: Notify::new(),
            drain: tokio::sync::watch::channel(false).0,
        }
    }
}

impl Gate {
    /// A gate that is loading (refusing work) until [`Gate::open`].
    pub fn new() -> Arc<Self> {
        Arc::new(Self::default())
    }

    /// Starts admitting work.
    pub fn open(&self) {
        self.phase.store(SERVING, Ordering::Release);
    }

    /// Stops admitting work and tells open streams to finish.
    pub fn begin_drain(&self) {
        self.phase.store(DRAINING, Ordering::Release);
        self.drain.send_replace(true);
    }

    /// Whether the server is draining.
    pub fn draining(&self) -> bool {
        self.phase.load(Ordering::Acquire) == DRAINING
    }

    /// Resolves once draining has begun (for streams to stop reading new messages).
    pub fn drain_signal(&self) -> impl std::future::Future<Output = ()> + Send + 'static {
        let mut rx = self.drain.subscribe();
        async move {
            let _ = rx.wait_for(|d| *d).await;
        }
    }

    /// Admits one request, or UNAVAILABLE while loading or draining. The [`Work`] guard
    /// counts it in flight until dropped.
    pub fn admit(self: &Arc<Self>) -> Result<Work, Status> {
        // Count first, then check: begin_drain followed by a zero count means nothing new
        // can slip in after `drained` returns.
        self.in_flight.fetch_add(1, Ordering::AcqRel);
        let work = Work { gate: self.clone() };
        match self.phase.load(Ordering::Acquire) {
            SERVING => Ok(work),
            LOADING => Err(Status::unavailable(
                "the server is loading its saved state; retry shortly",
            )),
            _ => Err(Status::unavailable(
                "the server is shutting down and takes no new work",
            )),
        }
    }

    /// Requests in flight.
    pub fn in_flight(&self) -> usize {
        self.in_flight.load(Ordering::Acquire)
    }

    /// Waits until nothing is in flight.
    pub async fn drained(&self) {
        loop {
            let notified = self.idle.notified();
            if self.in_flight() == 0 {
                return;
            }
            notified.await;
        }
    }
}

/// One admitted request, in flight until dropped.
#[derive(Debug)]
pub struct Work {
    gate: Arc<Gate>,
}

impl Drop for Work {
    fn drop(&mut self) {
        if self.gate.in_flight.fetch_sub(1, Ordering::AcqRel) == 1 {
            self.gate.idle.notify_waiters();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn the_gate_refuses_while_loading_and_draining_and_counts_work() {
        let g = Gate::new();
        assert_eq!(g.admit().unwrap_err().code(), tonic::Code::Unavailable);
        assert_eq!(g.in_flight(), 0);
        g.open();
        let w = g.admit().unwrap();
        assert_eq!(g.in_flight(), 1);
        g.begin_drain();
        assert!(g.admit().unwrap_err().message().contains("shutting down"));
        let g2 = g.clone();
        let waiter = tokio::spawn(async move { g2.drained().await });
        tokio::task::yield_now().await;
        assert!(!waiter.is_finished());
        drop(w);
        waiter.await.unwrap();
        g.drain_signal().await;
    }
}
