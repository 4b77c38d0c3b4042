//! Per-agent quotas on concurrent requests and queued act rows: a unary call past a quota
//! is refused (RESOURCE_EXHAUSTED on the wire); a stream message waits.

use crate::error::DiceError;
use std::sync::Arc;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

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

    fn rows_needed(&self, rows: usize) -> Result<u32, DiceError> {
        if rows > self.limits.max_queued_rows {
            return Err(DiceError::ResourceExhausted(format!(
                "{rows} act rows in one request exceed this agent's queue of {} rows \
                 (limits.max_queued_rows)",
                self.limits.max_queued_rows
            )));
        }
        Ok(rows as u32)
    }

    /// A permit for one request carrying `rows` act rows (0 for non-act work), or
    /// RESOURCE_EXHAUSTED when the agent is at a limit.
    pub fn try_acquire(&self, rows: usize) -> Result<QuotaPermit, DiceError> {
        let n = self.rows_needed(rows)?;
        let request = self.requests.clone().try_acquire_owned().map_err(|_| {
            DiceError::ResourceExhausted(format!(
                "this agent already has {} requests in flight (limits.max_concurrent_requests); \
                 retry with backoff",
                self.limits.max_concurrent_requests
            ))
        })?;
        let rows = if n == 0 {
            None
        } else {
            Some(self.rows.clone().try_acquire_many_owned(n).map_err(|_| {
                DiceError::ResourceExhausted(format!(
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
    pub async fn acquire(&self, rows: usize) -> Result<QuotaPermit, DiceError> {
        let n = self.rows_needed(rows)?;
        let closed = |_| DiceError::Unavailable("the agent was deleted".into());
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
        assert!(matches!(e, DiceError::ResourceExhausted(_)), "{e}");
        assert!(e.to_string().contains("max_queued_rows"), "{e}");
        let b = q.try_acquire(4).unwrap();
        let e = q.try_acquire(0).unwrap_err();
        assert!(e.to_string().contains("max_concurrent_requests"), "{e}");
        drop((a, b));
        assert!(q.try_acquire(10).is_ok());
        assert!(q.try_acquire(11).is_err());
    }
}
