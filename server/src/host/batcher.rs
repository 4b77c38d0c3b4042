//! Dynamic batching of act requests for one agent.
//!
//! One thread owns the queue and the acting snapshot (its own copy of the networks);
//! handlers hold a cloneable [`Batcher`] and send it validated jobs with a `oneshot`
//! reply. Requests that arrive within `max_wait_us` of the first queued one, up to
//! `max_rows` observation rows, run as one forward pass (they must share mode and `K`;
//! others wait for the next pass). The window opens only after a pass that held several
//! requests (callers that overlap); after a pass of one request, the next pass takes what
//! is already queued and starts at once, so a lone caller never waits for company. Requests whose caller has gone or whose deadline has
//! passed are dropped before the forward pass. The learner publishes new weights through
//! the same queue, so a forward pass never waits for training and every reply names
//! exactly one policy version.

use super::stats::ActStats;
use crate::agent::act::{ActMode, ActOutput, ActRequest, Policy};
use crate::agent::normalize::Normalizer;
use crate::agent::{finalize_prior, Nets};
use crate::config::Config;
use crate::error::DiceError;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tch::{Device, Tensor};
use tokio::sync::oneshot;

/// Batching limits.
#[derive(Debug, Clone, Copy)]
pub struct BatchLimits {
    /// Most observation rows in one forward pass (a larger single request runs alone).
    pub max_rows: usize,
    /// Longest wait for more requests after the first one, microseconds (only after a
    /// pass that batched several requests).
    pub max_wait_us: u64,
}

/// One validated act call, queued: the engine's request with its data owned.
#[derive(Debug, Clone)]
pub struct ActJob {
    /// The request; its `k` is resolved (`Some`), so jobs batch by their real K.
    pub request: ActRequest<'static>,
    /// States `S` in it.
    pub states: usize,
    /// Drop the job when it is still queued at this time.
    pub deadline: Option<Instant>,
}

/// Where one request's time went.
#[derive(Debug, Clone, Copy, Default)]
pub struct BatchTimings {
    /// In the queue.
    pub queue_us: u64,
    /// The forward pass.
    pub compute_us: u64,
    /// Rows in the forward pass.
    pub batch_rows: u32,
    /// Requests in the forward pass.
    pub batch_requests: u32,
}

/// A reply: the output and its timings, or the error of its batch.
pub type ActReply = Result<(ActOutput, BatchTimings), Arc<DiceError>>;

/// Weights for the acting snapshot.
pub struct PolicyUpdate {
    /// Rebuild the networks for this config first (new agent, loaded checkpoint).
    pub rebuild: Option<Config>,
    /// Normaliser to use from now on.
    pub norm: Normalizer,
    /// Weights from [`Nets::acting_weights`].
    pub weights: Vec<(String, Tensor)>,
    /// Their version.
    pub version: u64,
}

struct Entry {
    job: ActJob,
    reply: oneshot::Sender<ActReply>,
    queued: Instant,
}

impl Entry {
    fn key(&self) -> (ActMode, Option<usize>, bool) {
        let r = &self.job.request;
        (r.mode, r.k, r.has_base_chunks())
    }
}

enum Msg {
    Act(Entry),
    Publish(Box<PolicyUpdate>),
}

/// Handle to an agent's batching thread. Cloning is cheap; the thread stops when the last
/// handle is dropped.
#[derive(Clone)]
pub struct Batcher {
    tx: mpsc::Sender<Msg>,
    /// Counters and latency windows, shared with the Stats RPC.
    pub stats: Arc<Mutex<ActStats>>,
    /// Requests submitted (answered, dropped or still waiting): counted without the stats
    /// lock, so submitting never waits for the act thread.
    submitted: Arc<AtomicU64>,
}

impl Batcher {
    /// Starts the batching thread for networks on `device`.
    pub fn spawn(name: &str, device: Device, limits: BatchLimits, seed: u64) -> Self {
        let (tx, rx) = mpsc::channel();
        let stats = Arc::new(Mutex::new(ActStats::default()));
        let worker = Worker {
            rx,
            limits,
            device,
            stats: stats.clone(),
            snapshot: None,
            backlog: VecDeque::new(),
            rng: StdRng::seed_from_u64(seed),
            // Until a pass shows otherwise, assume callers that overlap.
            last_requests: 2,
        };
        std::thread::Builder::new()
            .name(format!("act-{name}"))
            .spawn(move || worker.run())
            .expect("spawning a thread only fails when the OS is out of resources");
        Self {
            tx,
            stats,
            submitted: Arc::new(AtomicU64::new(0)),
        }
    }

    /// Queues `job`; the receiver yields its reply.
    pub fn submit(&self, job: ActJob) -> oneshot::Receiver<ActReply> {
        let (reply, rx) = oneshot::channel();
        self.submitted.fetch_add(1, Ordering::Relaxed);
        // A send error means the worker is gone; dropping `reply` then closes `rx`.
        let _ = self.tx.send(Msg::Act(Entry {
            job,
            reply,
            queued: Instant::now(),
        }));
        rx
    }

    /// Requests submitted and not yet answered or dropped.
    pub fn queued(&self) -> u64 {
        let done = {
            let s = self.stats.lock().unwrap_or_else(|e| e.into_inner());
            s.requests + s.dropped
        };
        self.submitted.load(Ordering::Relaxed).saturating_sub(done)
    }

    /// Publishes new acting weights; requests queued after this see them.
    pub fn publish(&self, update: PolicyUpdate) {
        let _ = self.tx.send(Msg::Publish(Box::new(update)));
    }
}

struct Snapshot {
    cfg: Config,
    norm: Normalizer,
    nets: Nets,
    version: u64,
}

struct Worker {
    rx: mpsc::Receiver<Msg>,
    limits: BatchLimits,
    device: Device,
    stats: Arc<Mutex<ActStats>>,
    snapshot: Option<Snapshot>,
    backlog: VecDeque<Entry>,
    rng: StdRng,
    /// Requests in the previous pass: the next pass waits `max_wait_us` for more only
    /// when it held several.
    last_requests: usize,
}

impl Worker {
    fn run(mut self) {
        while let Some(batch) = self.next_batch() {
            self.forward(batch);
        }
    }

    /// Blocks for the next batch; `None` once every handle is gone and the queue is empty.
    fn next_batch(&mut self) -> Option<Vec<Entry>> {
        let first = match self.backlog.pop_front() {
            Some(e) => e,
            None => loop {
                match self.rx.recv().ok()? {
                    Msg::Act(e) => break e,
                    Msg::Publish(u) => self.apply(*u),
                }
            },
        };
        let key = first.key();
        let wait = if self.last_requests > 1 {
            self.limits.max_wait_us
        } else {
            0 // a lone caller: take what is queued already, start now
        };
        let until = first.queued + Duration::from_micros(wait);
        let mut rows = first.job.states;
        let mut batch = vec![first];
        let mut i = 0;
        while i < self.backlog.len() && rows < self.limits.max_rows {
            let e = &self.backlog[i];
            if e.key() == key && rows + e.job.states <= self.limits.max_rows {
                rows += e.job.states;
                batch.extend(self.backlog.remove(i));
            } else {
                i += 1;
            }
        }
        while rows < self.limits.max_rows {
            match self
                .rx
                .recv_timeout(until.saturating_duration_since(Instant::now()))
            {
                Ok(Msg::Act(e))
                    if e.key() == key && rows + e.job.states <= self.limits.max_rows =>
                {
                    rows += e.job.states;
                    batch.push(e);
                }
                Ok(Msg::Act(e)) => self.backlog.push_back(e),
                Ok(Msg::Publish(u)) => self.apply(*u),
                Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => break,
            }
        }
        self.last_requests = batch.len();
        Some(batch)
    }

    fn apply(&mut self, u: PolicyUpdate) {
        let result = (|| -> crate::error::Result<()> {
            if let Some(cfg) = u.rebuild {
                let compute = crate::device::effective_precision(
                    cfg.act.precision,
                    self.device,
                    "act.precision",
                );
                let nets = Nets::for_acting(&cfg, self.device, compute)?;
                self.snapshot = Some(Snapshot {
                    cfg,
                    norm: u.norm.clone(),
                    nets,
                    version: u.version,
                });
            }
            let snap = self.snapshot.as_mut().ok_or_else(|| {
                DiceError::FailedPrecondition("weights published before the networks".into())
            })?;
            snap.nets.load_acting_weights(&u.weights)?;
            if u.weights.iter().any(|(k, _)| k.starts_with("prior:")) {
                finalize_prior(&mut snap.nets, &snap.cfg);
            }
            snap.norm = u.norm;
            snap.version = u.version;
            Ok(())
        })();
        if let Err(e) = result {
            tracing::error!("publishing acting weights failed: {e}. This is a bug.");
        }
    }

    fn forward(&mut self, batch: Vec<Entry>) {
        let now = Instant::now();
        let (live, dropped): (Vec<Entry>, Vec<Entry>) = batch
            .into_iter()
            .partition(|e| !e.reply.is_closed() && e.job.deadline.is_none_or(|d| d > now));
        let mut stats = self.stats.lock().unwrap_or_else(|e| e.into_inner());
        stats.dropped += dropped.len() as u64;
        drop(stats);
        for e in dropped {
            let _ = e.reply.send(Err(Arc::new(DiceError::DeadlineExceeded(
                "the request expired in the act queue".into(),
            ))));
        }
        if live.is_empty() {
            return;
        }
        let seeds: Vec<u64> = live
            .iter()
            .map(|e| e.job.request.seed.unwrap_or_else(|| self.rng.random()))
            .collect();
        let t0 = Instant::now();
        let outputs = match &self.snapshot {
            None => Err(DiceError::FailedPrecondition(
                "the agent has no trained prior yet: upload demos and call Pretrain".into(),
            )),
            Some(snap) => {
                let policy = Policy {
                    cfg: &snap.cfg,
                    norm: &snap.norm,
                    nets: &snap.nets,
                    version: snap.version,
                };
                let reqs: Vec<&ActRequest<'_>> = live.iter().map(|e| &e.job.request).collect();
                policy.act_batch(&reqs, &seeds)
            }
        };
        let compute_us = t0.elapsed().as_micros() as u64;
        let rows: usize = live.iter().map(|e| e.job.states).sum();
        let mut stats = self.stats.lock().unwrap_or_else(|e| e.into_inner());
        stats.batches += 1;
        stats.rows += rows as u64;
        stats.max_rows = stats.max_rows.max(rows as u32);
        stats.rows_hist.observe(rows as f64);
        match outputs {
            Ok(outs) => {
                for (e, out) in live.into_iter().zip(outs) {
                    let timings = BatchTimings {
                        queue_us: (t0 - e.queued).as_micros() as u64,
                        compute_us,
                        batch_rows: rows as u32,
                        batch_requests: seeds.len() as u32,
                    };
                    stats.requests += 1;
                    stats.queue_us.push(timings.queue_us as f64);
                    stats.latency_us.push(e.queued.elapsed().as_micros() as f64);
                    for &q in &out.q {
                        stats.q.push(q as f64);
                    }
                    let _ = e.reply.send(Ok((out, timings)));
                }
            }
            Err(err) => {
                let err = Arc::new(err);
                for e in live {
                    stats.requests += 1;
                    let _ = e.reply.send(Err(err.clone()));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agent::Agent;

    fn agent() -> Agent {
        let cfg = Config::resolve("builtin", &["prior.width=16".into()]).unwrap();
        let norm = Normalizer::identity(cfg.task.obs_dim, cfg.task.act_dim);
        Agent::new(cfg, Device::Cpu, norm).unwrap()
    }

    fn batcher(agent: &Agent, max_wait_us: u64) -> Batcher {
        let b = Batcher::spawn(
            "test",
            Device::Cpu,
            BatchLimits {
                max_rows: 64,
                max_wait_us,
            },
            7,
        );
        b.publish(PolicyUpdate {
            rebuild: Some(agent.cfg.clone()),
            norm: agent.norm.clone(),
            weights: agent.acting_weights(true),
            version: 3,
        });
        b
    }

    fn job(i: usize, deadline: Option<Instant>) -> ActJob {
        ActJob {
            request: ActRequest {
                obs: (0..6).map(|j| ((i * 6 + j) as f32 * 0.37).sin()).collect(),
                mode: ActMode::BestOfN,
                k: Some(4),
                seed: Some(100 + i as u64),
                return_candidates: true,
                latents: None,
                images: vec![],
            },
            states: 1,
            deadline,
        }
    }

    #[test]
    fn batched_replies_match_single_requests_for_the_same_seed() {
        let agent = agent();
        let b = batcher(&agent, 200_000);
        let rx: Vec<_> = (0..8).map(|i| b.submit(job(i, None))).collect();
        for (i, rx) in rx.into_iter().enumerate() {
            let (out, t) = rx.blocking_recv().unwrap().unwrap();
            let j = job(i, None);
            let alone = agent
                .policy()
                .act_batch(&[&j.request], &[j.request.seed.unwrap()])
                .unwrap();
            assert_eq!(out.chosen, alone[0].chosen);
            for (a, b) in out.chunks.iter().zip(&alone[0].chunks) {
                assert!((a - b).abs() < 1e-5, "{a} vs {b}");
            }
            assert_eq!(out.q_heads.as_ref().map(Vec::len), Some(5 * 4));
            assert_eq!(out.policy_version, 3);
            assert!(t.batch_requests >= 1);
        }
        let stats = b.stats.lock().unwrap().clone();
        assert_eq!(stats.requests, 8);
        assert!(stats.batches < 8, "8 requests in {} passes", stats.batches);
        assert!(stats.max_rows > 1);
    }

    #[test]
    fn cancelled_and_expired_requests_are_dropped_before_the_forward_pass() {
        let agent = agent();
        let b = batcher(&agent, 500_000);
        let kept = b.submit(job(0, None));
        drop(b.submit(job(1, None)));
        let expired = b.submit(job(2, Some(Instant::now())));
        assert!(kept.blocking_recv().unwrap().is_ok());
        let err = expired.blocking_recv().unwrap().unwrap_err();
        assert!(matches!(*err, DiceError::DeadlineExceeded(_)), "{err}");
        let stats = b.stats.lock().unwrap().clone();
        assert_eq!((stats.requests, stats.dropped), (1, 2));
    }

    #[test]
    fn requests_before_any_weights_fail_with_a_precondition() {
        let b = Batcher::spawn(
            "empty",
            Device::Cpu,
            BatchLimits {
                max_rows: 8,
                max_wait_us: 0,
            },
            1,
        );
        let err = b.submit(job(0, None)).blocking_recv().unwrap().unwrap_err();
        assert!(matches!(*err, DiceError::FailedPrecondition(_)), "{err}");
    }

    #[test]
    fn published_weights_reach_later_requests() {
        let mut agent = agent();
        let b = batcher(&agent, 0);
        let before = b.submit(job(0, None)).blocking_recv().unwrap().unwrap().0;
        tch::no_grad(|| {
            for (_, t) in agent.nets.critic_vs.variables() {
                let _ = t.shallow_clone().fill_(0.5);
            }
        });
        agent.counters.policy_version = 9;
        b.publish(PolicyUpdate {
            rebuild: None,
            norm: agent.norm.clone(),
            weights: agent.acting_weights(false),
            version: 9,
        });
        let after = b.submit(job(0, None)).blocking_recv().unwrap().unwrap().0;
        assert_eq!((before.policy_version, after.policy_version), (3, 9));
        assert_ne!(before.q, after.q);
    }

    #[test]
    fn the_window_opens_only_after_a_pass_that_batched_several_requests() {
        let agent = agent();
        let window = Duration::from_millis(300);
        let b = batcher(&agent, window.as_micros() as u64);
        let queue = |rx: oneshot::Receiver<ActReply>| {
            let (_, t) = rx.blocking_recv().unwrap().unwrap();
            (Duration::from_micros(t.queue_us), t.batch_requests)
        };
        // The first pass assumes company and waits its window: two requests ride in it.
        let pair = [b.submit(job(0, None)), b.submit(job(1, None))];
        let got: Vec<_> = pair.into_iter().map(queue).collect();
        assert!(
            got[0].0 >= window.mul_f64(0.9) && got.iter().all(|g| g.1 == 2),
            "{got:?}"
        );
        // After a pass of several, the window is open: a request alone waits it out...
        let (waited, n) = queue(b.submit(job(2, None)));
        assert!(waited >= window.mul_f64(0.9) && n == 1, "{waited:?}, {n}");
        // ...and after a pass of one, a lone caller's next request starts at once.
        let (waited, n) = queue(b.submit(job(3, None)));
        assert!(
            waited < window / 3 && n == 1,
            "a lone request queued {waited:?}"
        );
    }
}
