//! Admission: whether the server takes work now (loading, serving, draining), how much is
//! in flight (so SIGTERM can wait for it), and per-agent quotas on concurrent requests and
//! queued act rows. Unary calls past a quota get RESOURCE_EXHAUSTED; stream messages wait.

use std::sync::atomic::{AtomicU8, AtomicUsize, Ordering};
use std::sync::Arc;
use tokio::sync::{Notify, OwnedSemaphorePermit, Semaphore};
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

/// Per-agent limits.
#[derive(Debug, Clone, Copy)]
pub struct QuotaLimits {
    /// Requests in flight at once.
    pub max_concurrent_requests: usize,
    /// Act rows waiting for or in a forward pass.
    pub max_queued_rows: usize,
    /// Steps held in unfinished episodes.
    pub max_staged_steps: usize,
}

/// One agent's quotas.
#[derive(Debug)]
pub struct Quota {
    limits: QuotaLimits,
    requests: Arc<Semaphore>,
    rows: Arc<Semaphore>,
}

/// Held while a request runs; releases its quota when dropped.
#[derive(Debug)]
pub struct QuotaPermit {
    _request: OwnedSemaphorePermit,
    _rows: Option<OwnedSemaphorePermit>,
}

impl Quota {
    /// Quotas at `limits`.
    pub fn new(limits: QuotaLimits) -> Self {
        Self {
            limits,
            requests: Arc::new(Semaphore::new(limits.max_concurrent_requests)),
            rows: Arc::new(Semaphore::new(limits.max_queued_rows)),
        }
    }

    /// The limits this quota enforces.
    pub fn limits(&self) -> QuotaLimits {
        self.limits
    }

    fn rows_needed(&self, rows: usize) -> Result<u32, Status> {
        if rows > self.limits.max_queued_rows {
            return Err(Status::resource_exhausted(format!(
                "{rows} act rows in one request exceed this agent's queue of {} rows \
                 (limits.max_queued_rows)",
                self.limits.max_queued_rows
            )));
        }
        Ok(rows as u32)
    }

    /// A permit for one request carrying `rows` act rows (0 for non-act work), or
    /// RESOURCE_EXHAUSTED when the agent is at a limit.
    pub fn try_acquire(&self, rows: usize) -> Result<QuotaPermit, Status> {
        let n = self.rows_needed(rows)?;
        let request = self.requests.clone().try_acquire_owned().map_err(|_| {
            Status::resource_exhausted(format!(
                "this agent already has {} requests in flight (limits.max_concurrent_requests); \
                 retry with backoff",
                self.limits.max_concurrent_requests
            ))
        })?;
        let rows = if n == 0 {
            None
        } else {
            Some(self.rows.clone().try_acquire_many_owned(n).map_err(|_| {
                Status::resource_exhausted(format!(
                    "this agent's act queue is full ({} rows queued, limits.max_queued_rows); \
                     retry with backoff",
                    self.limits.max_queued_rows - self.rows.available_permits()
                ))
            })?)
        };
        Ok(QuotaPermit {
            _request: request,
            _rows: rows,
        })
    }

    /// Like [`Quota::try_acquire`] but waits for room (stream messages).
    pub async fn acquire(&self, rows: usize) -> Result<QuotaPermit, Status> {
        let n = self.rows_needed(rows)?;
        let closed = |_| Status::unavailable("the agent was deleted");
        let request = self
            .requests
            .clone()
            .acquire_owned()
            .await
            .map_err(closed)?;
        let rows = if n == 0 {
            None
        } else {
            Some(
                self.rows
                    .clone()
                    .acquire_many_owned(n)
                    .await
                    .map_err(closed)?,
            )
        };
        Ok(QuotaPermit {
            _request: request,
            _rows: rows,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quotas_refuse_past_their_limits_and_release_on_drop() {
        let q = Quota::new(QuotaLimits {
            max_concurrent_requests: 2,
            max_queued_rows: 10,
            max_staged_steps: 100,
        });
        let a = q.try_acquire(6).unwrap();
        let e = q.try_acquire(6).unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(e.message().contains("max_queued_rows"), "{}", e.message());
        let b = q.try_acquire(4).unwrap();
        let e = q.try_acquire(0).unwrap_err();
        assert!(
            e.message().contains("max_concurrent_requests"),
            "{}",
            e.message()
        );
        drop((a, b));
        assert!(q.try_acquire(10).is_ok());
        assert!(q.try_acquire(11).is_err());
    }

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
