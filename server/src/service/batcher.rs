//! Dynamic batching of act requests for one agent.
//!
//! One thread owns the queue and the acting snapshot (its own copy of the networks);
//! handlers hold a cloneable [`Batcher`] and send it validated jobs with a `oneshot`
//! reply. Requests that arrive within `max_wait_us` of the first queued one, up to
//! `max_rows` observation rows, run as one forward pass (they must share mode and `K`;
//! others wait for the next pass). Requests whose caller has gone or whose deadline has
//! passed are dropped before the forward pass. The learner publishes new weights through
//! the same queue, so a forward pass never waits for training and every reply names
//! exactly one policy version.

use super::stats::ActStats;
use crate::agent::act::{ActMode, ActOutput, ActRequest, ExternalProposals, Policy};
use crate::agent::normalize::Normalizer;
use crate::agent::{finalize_prior, Nets};
use crate::config::Config;
use crate::error::DiceError;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::collections::VecDeque;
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
    /// Longest wait for more requests after the first one, microseconds.
    pub max_wait_us: u64,
}

/// One validated act call.
#[derive(Debug, Clone)]
pub struct ActJob {
    /// Raw observations `[S * obs_dim]`.
    pub obs: Vec<f32>,
    /// States `S`.
    pub states: usize,
    /// Mode.
    pub mode: ActMode,
    /// Candidates per state.
    pub k: usize,
    /// Latent seed (`None`: drawn by the batcher).
    pub seed: Option<u64>,
    /// Return every candidate and per-head Q.
    pub return_candidates: bool,
    /// External proposals `(z, base)`, each `[S * K * C]`.
    pub external: Option<(Vec<f32>, Vec<f32>)>,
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
    fn key(&self) -> (ActMode, usize, bool) {
        (self.job.mode, self.job.k, self.job.external.is_some())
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
        };
        std::thread::Builder::new()
            .name(format!("act-{name}"))
            .spawn(move || worker.run())
            .expect("spawning a thread only fails when the OS is out of resources");
        Self { tx, stats }
    }

    /// Queues `job`; the receiver yields its reply.
    pub fn submit(&self, job: ActJob) -> oneshot::Receiver<ActReply> {
        let (reply, rx) = oneshot::channel();
        // A send error means the worker is gone; dropping `reply` then closes `rx`.
        let _ = self.tx.send(Msg::Act(Entry {
            job,
            reply,
            queued: Instant::now(),
        }));
        rx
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
        let until = first.queued + Duration::from_micros(self.limits.max_wait_us);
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
        Some(batch)
    }

    fn apply(&mut self, u: PolicyUpdate) {
        let result = (|| -> crate::error::Result<()> {
            if let Some(cfg) = u.rebuild {
                let nets = Nets::new(&cfg, self.device);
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
            .map(|e| e.job.seed.unwrap_or_else(|| self.rng.random()))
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
                let reqs: Vec<ActRequest<'_>> = live.iter().map(|e| request(&e.job)).collect();
                let refs: Vec<&ActRequest<'_>> = reqs.iter().collect();
                policy.act_batch(&refs, &seeds)
            }
        };
        let compute_us = t0.elapsed().as_micros() as u64;
        let rows: usize = live.iter().map(|e| e.job.states).sum();
        let mut stats = self.stats.lock().unwrap_or_else(|e| e.into_inner());
        stats.batches += 1;
        stats.rows += rows as u64;
        stats.max_rows = stats.max_rows.max(rows as u32);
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

fn request(job: &ActJob) -> ActRequest<'_> {
    ActRequest {
        obs: &job.obs,
        mode: job.mode,
        k: Some(job.k),
        seed: job.seed,
        return_candidates: job.return_candidates,
        external: job
            .external
            .as_ref()
            .map(|(z, base)| ExternalProposals { z, base }),
    }
}
