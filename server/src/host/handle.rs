//! One hosted agent: the engine (learner, replay, counters) behind a fair mutex, its
//! batcher, and push de-duplication by `(session, seq_no)`.

use super::batcher::{BatchLimits, Batcher, PolicyUpdate};
use super::durable::{AgentMeta, Journal, RestoredSessions, KIND_DEMOS, KIND_PUSH};
use super::quota::{Quota, QuotaLimits};
use super::stats::{Summary, Window};
use crate::agent::{Agent, Counters};
use crate::config::{Config, PriorKind};
use crate::error::{DiceError, Result};
use crate::prior::pretrain::PretrainTick;
use crate::replay::{Episode, Step};
use parking_lot::{FairMutex, FairMutexGuard};
use std::collections::{HashMap, VecDeque};
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, RwLock};
use std::time::Instant;

/// Recent gradient steps whose losses the Stats RPC averages.
const LOSS_WINDOW: usize = 100;

/// The seq_nos a push session has stored: every value from `first` to `last` (pushes of a
/// session are consecutive), which is exactly the de-duplication window.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(from = "StoredSession")]
pub struct PushSession {
    /// The first stored seq_no.
    pub first: u64,
    /// The last stored seq_no.
    pub last: u64,
}

/// How a session is kept in a snapshot: the window, or (snapshots before the window was
/// kept) the last seq_no alone, read as a window from 0.
#[derive(serde::Deserialize)]
#[serde(untagged)]
enum StoredSession {
    Window { first: u64, last: u64 },
    Last(u64),
}

impl From<StoredSession> for PushSession {
    fn from(s: StoredSession) -> Self {
        match s {
            StoredSession::Window { first, last } => Self { first, last },
            StoredSession::Last(last) => Self { first: 0, last },
        }
    }
}

/// What a push's `seq_no` is for its session: new (to store) or a repeat of a stored one.
/// A value before the session's first stored one, or past the next expected one, is an
/// error naming the window: it was never stored, so acknowledging it would lose data.
pub fn check_seq_no(name: &str, session: Option<&PushSession>, seq_no: u64) -> Result<bool> {
    let Some(w) = session else {
        return Ok(false);
    };
    if (w.first..=w.last).contains(&seq_no) {
        return Ok(true);
    }
    if seq_no == w.last + 1 {
        return Ok(false);
    }
    Err(DiceError::FailedPrecondition(format!(
        "seq_no of session {name:?}: expected {} (the next) or a stored one in {}..={} \
         (a repeat, answered as a duplicate), got {seq_no}",
        w.last + 1,
        w.first,
        w.last
    )))
}

/// One environment step, raw, as pushed by a client.
#[derive(Debug, Clone)]
pub struct PushedStep {
    /// Environment id (episode boundaries are per id).
    pub env_id: u64,
    /// Observation before.
    pub obs: Vec<f32>,
    /// Action.
    pub action: Vec<f32>,
    /// Reward.
    pub reward: f32,
    /// Terminal state reached.
    pub terminated: bool,
    /// Time limit hit.
    pub truncated: bool,
    /// Observation after.
    pub next_obs: Vec<f32>,
    /// External prior: proposals for `obs`, rows of `z ‖ raw base chunk` (`[M * 2C]`).
    pub proposals: Option<Vec<f32>>,
    /// External prior, on a step that ends its episode: proposals for `next_obs`.
    pub next_proposals: Option<Vec<f32>>,
    /// With `vision.cameras`: per camera, the uint8 image of `obs` (empty otherwise).
    pub images: Vec<Vec<u8>>,
    /// With `vision.cameras`, on a step that ends its episode: per camera, the image of
    /// `next_obs` (empty on other steps, whose next observation is their env's next `obs`).
    pub next_images: Vec<Vec<u8>>,
}

/// Result of a push.
#[derive(Debug, Clone, Copy, Default)]
pub struct PushAck {
    /// Steps stored.
    pub accepted: u64,
    /// The (session, seq_no) was stored before.
    pub duplicate: bool,
    /// Chunk transitions committed.
    pub committed: u64,
    /// Env-step counter after the push.
    pub env_steps: u64,
}

/// What a `Train` call did.
#[derive(Debug, Clone, Default)]
pub struct TrainOutcome {
    /// Mean named losses over the steps.
    pub losses: Vec<(String, f64)>,
    /// Gradient-step counter after.
    pub grad_steps: u64,
    /// Policy version published after.
    pub policy_version: u64,
}

/// The learner side of an agent.
pub struct Engine {
    /// The agent; `None` while it is out for pretraining.
    agent: Option<Agent>,
    /// Counters as of the last operation (kept while the agent is out).
    pub counters: Counters,
    /// Demonstrations uploaded before pretraining.
    pub pending_demos: Vec<Episode>,
    /// The demonstrations pretraining used, kept so `SelectPrior` can rebuild the demo
    /// buffer with another prior checkpoint's proposals.
    pretrain_demos: Vec<Episode>,
    /// The pretraining checkpoint steps kept for `SelectPrior` (empty until this process
    /// pretrains the agent).
    pub prior_checkpoints: Vec<u64>,
    /// Stored seq_nos per push session.
    sessions: HashMap<String, PushSession>,
    /// Steps accepted by pushes.
    pub pushed_steps: u64,
    /// Pushes acknowledged as duplicates.
    pub duplicate_pushes: u64,
    /// Demo transitions, online transitions and staged steps as of the last operation.
    pub replay_sizes: (u64, u64, u64),
    /// Per-coordinate action bounds of the demos (once the normaliser is fitted).
    pub bounds: Option<(Vec<f32>, Vec<f32>)>,
}

/// What `GetStats` and the metrics scrape read of the engine: a copy of its counters
/// published at the end of every engine operation ([`AgentHandle::with_agent`], install),
/// so a reader takes a short lock of its own and never waits for the gradient step
/// holding the engine.
#[derive(Debug, Clone, Default)]
pub struct EngineView {
    /// Counters.
    pub counters: Counters,
    /// Demo transitions, online transitions and staged steps.
    pub replay_sizes: (u64, u64, u64),
    /// Steps accepted by pushes.
    pub pushed_steps: u64,
    /// Pushes acknowledged as duplicates.
    pub duplicate_pushes: u64,
}

impl EngineView {
    fn of(eng: &Engine) -> Self {
        Self {
            counters: eng.counters.clone(),
            replay_sizes: eng.replay_sizes,
            pushed_steps: eng.pushed_steps,
            duplicate_pushes: eng.duplicate_pushes,
        }
    }
}

/// The recent gradient steps' losses and times, written after each step under a lock of
/// their own (not the engine's) and reduced only when read.
#[derive(Debug, Default)]
pub struct TrainRecord {
    losses: VecDeque<Vec<(&'static str, f64)>>,
    step_us: Window,
}

impl TrainRecord {
    fn record(&mut self, named: &[(&'static str, f64)], us: f64) {
        self.step_us.push(us);
        if self.losses.len() == LOSS_WINDOW {
            self.losses.pop_front();
        }
        self.losses.push_back(named.to_vec());
    }

    /// Mean of each named loss over the recent gradient steps.
    pub fn mean_losses(&self) -> HashMap<String, f64> {
        let mut out = HashMap::<String, f64>::new();
        for step in &self.losses {
            for (k, v) in step {
                *out.entry(k.to_string()).or_default() += v / self.losses.len() as f64;
            }
        }
        out
    }

    /// Gradient step time, microseconds.
    pub fn step_us(&self) -> Summary {
        self.step_us.summary()
    }
}

/// What both the engine and the lock-free readers see.
pub struct Flags {
    /// The prior is trained (or loaded, or external and normalised): acting may start.
    pub ready: AtomicBool,
    /// The background learner is on.
    pub background: AtomicBool,
    /// The agent was deleted: its learner thread stops.
    pub stopped: AtomicBool,
    /// Env steps (for the rollout mode without locking the engine).
    pub env_steps: AtomicU64,
    /// Vector steps as `f64` bits (for the rollout mode without locking the engine).
    vector_steps: AtomicU64,
    /// Gradient steps the update-to-data ratio owes (for the rate limiter).
    pub(super) grad_steps_due: AtomicU64,
    /// Pushes waiting for the engine: the learner lets them through between steps.
    pub(super) push_waiters: AtomicUsize,
    /// Gradient steps (for the rate limiter without locking the engine).
    pub(super) grad_steps: AtomicU64,
    pub(super) wake: (Mutex<()>, Condvar),
}

impl Flags {
    /// The env and vector step counters as last published (other fields zero).
    pub fn counters(&self) -> Counters {
        Counters {
            env_steps: self.env_steps.load(Ordering::Relaxed),
            vector_steps: f64::from_bits(self.vector_steps.load(Ordering::Relaxed)),
            ..Default::default()
        }
    }
}

/// One hosted agent.
pub struct AgentHandle {
    /// Id.
    pub id: String,
    // Fair, so a learner that re-locks right after each step cannot starve pushes.
    engine: FairMutex<Engine>,
    /// The config acting validates against, readable without waiting for the learner.
    cfg: RwLock<Arc<Config>>,
    /// Its batcher (acting snapshot).
    pub batcher: Batcher,
    /// Flags.
    pub flags: Flags,
    /// Request quotas, and the most steps held in open episodes (so a client that never
    /// ends an episode cannot grow the stager without bound).
    pub quota: Quota,
    /// Write-ahead log and snapshots, when durability is on. Locked after the engine.
    journal: parking_lot::Mutex<Option<Journal>>,
    /// The engine as of its last operation (locked after the engine, briefly).
    view: parking_lot::Mutex<EngineView>,
    /// Recent gradient steps (locked after the engine, briefly).
    pub train_record: parking_lot::Mutex<TrainRecord>,
}

impl AgentHandle {
    pub(super) fn new(
        id: String,
        agent: Agent,
        ready: bool,
        background: bool,
        limits: BatchLimits,
        quota: QuotaLimits,
    ) -> Arc<Self> {
        let batcher = Batcher::spawn(&id, agent.device, limits, agent.cfg.seed ^ 0xBA7C4);
        let handle = Arc::new(Self {
            id,
            engine: FairMutex::new(Engine {
                counters: agent.counters.clone(),
                agent: None,
                pending_demos: Vec::new(),
                pretrain_demos: Vec::new(),
                prior_checkpoints: Vec::new(),
                sessions: HashMap::new(),
                pushed_steps: 0,
                duplicate_pushes: 0,
                bounds: None,
                replay_sizes: (0, 0, 0),
            }),
            cfg: RwLock::new(Arc::new(agent.cfg.clone())),
            batcher,
            flags: Flags {
                ready: AtomicBool::new(false),
                background: AtomicBool::new(background),
                stopped: AtomicBool::new(false),
                env_steps: AtomicU64::new(agent.counters.env_steps),
                push_waiters: AtomicUsize::new(0),
                grad_steps: AtomicU64::new(agent.counters.grad_steps),
                vector_steps: AtomicU64::new(agent.counters.vector_steps.to_bits()),
                grad_steps_due: AtomicU64::new(agent.grad_steps_due()),
                wake: (Mutex::new(()), Condvar::new()),
            },
            quota: Quota::new(quota),
            journal: parking_lot::Mutex::new(None),
            view: parking_lot::Mutex::new(EngineView::default()),
            train_record: parking_lot::Mutex::new(TrainRecord::default()),
        });
        handle.install(agent, ready);
        let learner = handle.clone();
        std::thread::Builder::new()
            .name(format!("learn-{}", handle.id))
            .spawn(move || learner.background_loop())
            .expect("spawning a thread only fails when the OS is out of resources");
        handle
    }

    /// Locks the engine.
    pub fn engine(&self) -> FairMutexGuard<'_, Engine> {
        self.engine.lock()
    }

    /// Puts `agent` in place (new, pretrained or loaded) and rebuilds the acting snapshot.
    pub(super) fn install(&self, agent: Agent, ready: bool) {
        let mut eng = self.engine();
        *self.cfg.write().unwrap_or_else(|e| e.into_inner()) = Arc::new(agent.cfg.clone());
        if ready {
            eng.bounds = Some((agent.norm.act.lo.clone(), agent.norm.act.hi.clone()));
            self.batcher.publish(PolicyUpdate {
                rebuild: Some(agent.cfg.clone()),
                norm: agent.norm.clone(),
                weights: agent.acting_weights(true),
                version: agent.counters.policy_version,
            });
        }
        self.flags.ready.store(ready, Ordering::Release);
        self.put_back(&mut eng, agent);
    }

    /// Installs a loaded checkpoint's agent in place of this one. What belonged to the
    /// replaced state and no checkpoint holds goes with it: the push sessions (a push is
    /// `duplicate` only where the loaded state holds it, so a session starts afresh, as for
    /// an agent created from a checkpoint), the pretraining checkpoints `SelectPrior`
    /// chooses from with the demos kept for it, and demos pending pretraining.
    pub(super) fn replace(&self, agent: Agent) {
        {
            let mut eng = self.engine();
            eng.sessions.clear();
            eng.prior_checkpoints.clear();
            eng.pretrain_demos.clear();
            eng.pending_demos.clear();
        }
        self.install(agent, true);
    }

    /// Returns the agent to the engine and refreshes what readers see without it.
    fn put_back(&self, eng: &mut Engine, agent: Agent) {
        eng.counters = agent.counters.clone();
        eng.replay_sizes = (
            agent.replay.demo.len() as u64,
            agent.replay.online.len() as u64,
            agent.staged_steps() as u64,
        );
        self.flags
            .env_steps
            .store(agent.counters.env_steps, Ordering::Relaxed);
        self.flags
            .grad_steps
            .store(agent.counters.grad_steps, Ordering::Relaxed);
        self.flags
            .vector_steps
            .store(agent.counters.vector_steps.to_bits(), Ordering::Relaxed);
        self.flags
            .grad_steps_due
            .store(agent.grad_steps_due(), Ordering::Relaxed);
        eng.agent = Some(agent);
        *self.view.lock() = EngineView::of(eng);
    }

    /// The engine as of its last operation, without waiting for the engine lock.
    pub fn view(&self) -> EngineView {
        self.view.lock().clone()
    }

    /// Runs `f` on the agent under the engine lock, then refreshes the cached counters.
    pub fn with_agent<T>(&self, f: impl FnOnce(&mut Agent, &mut Engine) -> Result<T>) -> Result<T> {
        let mut guard = self.engine();
        let eng = &mut *guard;
        let mut agent = eng.agent.take().ok_or_else(|| {
            DiceError::FailedPrecondition(format!(
                "agent {:?} is pretraining; try again when it is done",
                self.id
            ))
        })?;
        let out = f(&mut agent, eng);
        self.put_back(eng, agent);
        out
    }

    /// The agent's config, without touching the engine lock.
    pub fn config(&self) -> Arc<Config> {
        self.cfg.read().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// Whether acting may start.
    pub fn ready(&self) -> bool {
        self.flags.ready.load(Ordering::Acquire)
    }

    /// FAILED_PRECONDITION unless acting may start.
    pub fn require_ready(&self) -> Result<()> {
        if self.ready() {
            Ok(())
        } else {
            Err(DiceError::FailedPrecondition(format!(
                "agent {:?} has no trained prior yet: upload demos and call Pretrain first",
                self.id
            )))
        }
    }

    /// Publishes the current actor and critic weights to the acting snapshot.
    pub(super) fn publish(&self, agent: &Agent) {
        self.batcher.publish(PolicyUpdate {
            rebuild: None,
            norm: agent.norm.clone(),
            weights: agent.acting_weights(false),
            version: agent.counters.policy_version,
        });
    }

    /// Stores validated demos: pending until pretraining, else straight into the demo
    /// buffer (all of them or, on an error, none); with durability on, `record` (the
    /// encoded episodes) is logged once they are known good and before they are stored.
    /// Returns (pending demos, chunk transitions added).
    pub fn add_demos(&self, demos: Vec<Episode>, record: Option<&[u8]>) -> Result<(u64, u64)> {
        self.with_agent(|agent, eng| {
            // Checked (and made into transitions) before the record is logged, so a log
            // never holds demos that replaying would refuse.
            let prepared = if self.ready() {
                Some(agent.prepare_demos(&demos)?)
            } else {
                None
            };
            if let (Some(j), Some(rec)) = (self.journal.lock().as_mut(), record) {
                j.append(KIND_DEMOS, rec)?;
            }
            match prepared {
                Some(prepared) => Ok((0, agent.insert_demos(prepared)? as u64)),
                None => {
                    eng.pending_demos.extend(demos);
                    Ok((eng.pending_demos.len() as u64, 0))
                }
            }
        })
    }

    /// Fits the normaliser on the pending demos, pretrains (unless the prior is external),
    /// fills the demo buffer and publishes. With `ckpt_dir`, the EMA weights of every
    /// periodic checkpoint are kept there for [`AgentHandle::select_prior`]. Returns
    /// (chosen step, demo transitions).
    pub fn pretrain(
        &self,
        steps: u64,
        ckpt_dir: Option<&Path>,
        on_tick: &mut dyn FnMut(&PretrainTick),
    ) -> Result<(u64, u64)> {
        let (mut agent, demos) = {
            let mut eng = self.engine();
            if self.ready() {
                return Err(DiceError::FailedPrecondition(format!(
                    "agent {:?} is already pretrained; create a new agent to pretrain again",
                    self.id
                )));
            }
            // The pending demos move into a running pretraining, so check for one first.
            let Some(agent) = eng.agent.take() else {
                return Err(DiceError::FailedPrecondition(format!(
                    "agent {:?} is pretraining now: wait for that Pretrain call to finish",
                    self.id
                )));
            };
            if eng.pending_demos.is_empty() {
                eng.agent = Some(agent);
                return Err(DiceError::FailedPrecondition(format!(
                    "agent {:?} has no demonstrations: upload some with UploadDemos first",
                    self.id
                )));
            }
            (agent, std::mem::take(&mut eng.pending_demos))
        };
        let result = (|| {
            agent.norm = crate::agent::demo_normalizer(&agent.cfg, &demos)?;
            if steps > 0 {
                agent.cfg.pretrain.steps = steps as usize;
            }
            let frozen =
                agent.cfg.prior.kind == PriorKind::External || agent.cfg.prior.is_imported();
            let chosen = if frozen {
                0
            } else {
                if let Some(dir) = ckpt_dir {
                    // Checkpoints of an earlier agent with this id must not be selectable.
                    if dir.exists() {
                        std::fs::remove_dir_all(dir).map_err(|e| DiceError::io(dir, e))?;
                    }
                    std::fs::create_dir_all(dir).map_err(|e| DiceError::io(dir, e))?;
                }
                agent
                    .pretrain_with(&demos, ckpt_dir, false, on_tick)?
                    .chosen_step as u64
            };
            Ok((chosen, agent.add_demos(&demos)? as u64))
        })();
        match result {
            Ok(r) => {
                self.install(agent, true);
                let mut eng = self.engine();
                eng.pretrain_demos = demos;
                eng.prior_checkpoints = ckpt_dir
                    .map(crate::agent::pretrain_checkpoint_steps)
                    .unwrap_or_default()
                    .into_iter()
                    .map(|s| s as u64)
                    .collect();
                Ok(r)
            }
            Err(e) => {
                let mut eng = self.engine();
                eng.pending_demos = demos;
                self.put_back(&mut eng, agent);
                Err(e)
            }
        }
    }

    /// Makes the EMA weights of pretraining step `step` (kept in `ckpt_dir`) the frozen
    /// prior, rebuilds the demo buffer and the acting snapshot ([`Agent::select_prior`]).
    pub fn select_prior(&self, step: u64, ckpt_dir: &Path) -> Result<()> {
        self.require_ready()?;
        self.with_agent(|agent, eng| {
            if eng.pretrain_demos.is_empty() {
                return Err(DiceError::FailedPrecondition(format!(
                    "agent {:?} holds no pretraining checkpoints: a prior checkpoint can \
                     be selected only after Pretrain in this server process, not for an \
                     agent created from or loaded with a checkpoint",
                    self.id
                )));
            }
            agent.select_prior(ckpt_dir, step as usize, &eng.pretrain_demos)?;
            self.batcher.publish(PolicyUpdate {
                rebuild: Some(agent.cfg.clone()),
                norm: agent.norm.clone(),
                weights: agent.acting_weights(true),
                version: agent.counters.policy_version,
            });
            Ok(())
        })
    }

    /// Stores a validated batch of steps unless `(session, seq_no)` was stored before (the
    /// service first waits out the rate limiter, [`AgentHandle::wait_for_learner`]). With
    /// durability on, `record` (the encoded request) is in the log before anything is
    /// applied; every step is checked first, so the log never holds a batch that fails.
    pub fn push(
        &self,
        session: &str,
        seq_no: u64,
        steps: &[PushedStep],
        record: Option<&[u8]>,
    ) -> Result<PushAck> {
        self.require_ready()?;
        self.flags.push_waiters.fetch_add(1, Ordering::AcqRel);
        let ack = self.with_agent(|agent, eng| {
            if check_seq_no(session, eng.sessions.get(session), seq_no)? {
                eng.duplicate_pushes += 1;
                return Ok(PushAck {
                    duplicate: true,
                    env_steps: agent.counters.env_steps,
                    ..Default::default()
                });
            }
            let (staged, after) = (agent.staged_steps(), staged_after(agent, steps));
            let max_staged = self.quota.limits().max_staged_steps;
            if after > max_staged {
                return Err(DiceError::ResourceExhausted(format!(
                    "agent {:?} would hold {after} steps of unfinished episodes after this push \
                     ({staged} now), past limits.max_staged_steps = {} (end episodes with \
                     terminated or truncated)",
                    self.id, max_staged
                )));
            }
            let encoded;
            let steps = if agent.cfg.vision.enabled() {
                encoded = encode_pushed(agent, steps)?;
                encoded.as_slice()
            } else {
                steps
            };
            for (i, s) in steps.iter().enumerate() {
                agent.check_step(&as_step(s)).map_err(|e| match e {
                    DiceError::Replay(e) => {
                        DiceError::invalid(format!("steps[{i}]"), "a valid step", e)
                    }
                    e => e,
                })?;
            }
            if let (Some(j), Some(rec)) = (self.journal.lock().as_mut(), record) {
                j.append(KIND_PUSH, rec)?;
            }
            let mut committed = 0;
            for s in steps {
                committed += agent.observe_step(s.env_id, &as_step(s))?;
            }
            eng.sessions
                .entry(session.to_string())
                .and_modify(|w| w.last = seq_no)
                .or_insert(PushSession {
                    first: seq_no,
                    last: seq_no,
                });
            eng.pushed_steps += steps.len() as u64;
            Ok(PushAck {
                accepted: steps.len() as u64,
                duplicate: false,
                committed: committed as u64,
                env_steps: agent.counters.env_steps,
            })
        });
        self.flags.push_waiters.fetch_sub(1, Ordering::AcqRel);
        self.wake();
        ack
    }

    /// Runs `steps` gradient steps, releasing the engine between steps so pushes
    /// interleave; publishes the weights after. Returns mean named losses.
    pub fn train(&self, steps: u32) -> Result<TrainOutcome> {
        self.require_ready()?;
        let mut sums: Vec<(String, f64)> = Vec::new();
        for _ in 0..steps {
            self.with_agent(|agent, _| {
                let named = train_once(agent, &self.train_record)?;
                if sums.is_empty() {
                    sums = named.iter().map(|(k, _)| (k.to_string(), 0.0)).collect();
                }
                for ((_, s), (_, v)) in sums.iter_mut().zip(&named) {
                    *s += v;
                }
                Ok(())
            })?;
        }
        self.with_agent(|agent, _| {
            self.publish(agent);
            Ok(TrainOutcome {
                losses: sums
                    .into_iter()
                    .map(|(k, s)| (k, s / steps.max(1) as f64))
                    .collect(),
                grad_steps: agent.counters.grad_steps,
                policy_version: agent.counters.policy_version,
            })
        })
    }

    /// Turns the background learner on or off (recorded in `agent.json` when durable).
    pub fn set_background(&self, on: bool) -> Result<()> {
        self.flags.background.store(on, Ordering::Release);
        self.wake();
        if !on && self.ready() {
            // Waits out a gradient step in progress (the background loop re-checks the flag
            // under the engine lock, so none starts after this) and hands acting the
            // current weights: acts after this call use what a checkpoint now saves, not a
            // snapshot up to `PUBLISH_EVERY_STEPS` steps older.
            self.with_agent(|agent, _| {
                self.publish(agent);
                Ok(())
            })?;
        }
        if let Some(j) = self.journal.lock().as_ref() {
            j.write_meta(&self.meta())?;
        }
        Ok(())
    }

    /// What `agent.json` records.
    pub fn meta(&self) -> AgentMeta {
        AgentMeta {
            id: self.id.clone(),
            config: self.config().to_toml(),
            background: self.flags.background.load(Ordering::Acquire),
        }
    }

    /// Attaches the durable log (new agents, or after recovery replayed it).
    pub(super) fn attach_journal(&self, journal: Journal) {
        *self.journal.lock() = Some(journal);
    }

    /// Whether pushes and demo uploads are logged.
    pub fn durable(&self) -> bool {
        self.journal.lock().is_some()
    }

    /// Restores push de-duplication state from a snapshot.
    pub(super) fn restore_sessions(&self, r: RestoredSessions) {
        let mut eng = self.engine();
        eng.sessions = r.sessions;
        eng.pushed_steps = r.pushed_steps;
        eng.duplicate_pushes = r.duplicate_pushes;
    }

    /// Writes a snapshot now (durable, trained agents); `only_if_changed` skips an agent
    /// with nothing new since its last one. Returns the snapshot folder.
    pub fn snapshot(&self, only_if_changed: bool) -> Result<Option<std::path::PathBuf>> {
        if !self.ready() || !self.durable() {
            return Ok(None);
        }
        self.with_agent(|agent, eng| {
            let mut guard = self.journal.lock();
            let Some(j) = guard.as_mut() else {
                return Ok(None);
            };
            if only_if_changed && !j.dirty(agent.counters.grad_steps) {
                return Ok(None);
            }
            j.snapshot(agent, &eng.sessions, eng.pushed_steps, eng.duplicate_pushes)
                .map(Some)
        })
    }

    /// A periodic snapshot if one is due.
    pub fn snapshot_if_due(&self) -> Result<Option<std::path::PathBuf>> {
        let due = self.ready()
            && self
                .journal
                .lock()
                .as_ref()
                .is_some_and(|j| j.snapshot_due(self.flags.grad_steps.load(Ordering::Relaxed)));
        if due {
            self.snapshot(true)
        } else {
            Ok(None)
        }
    }

    /// Flushes the log to disk (the `interval` fsync policy).
    pub fn sync_journal(&self) -> Result<()> {
        match self.journal.lock().as_mut() {
            Some(j) => j.sync(),
            None => Ok(()),
        }
    }

    pub(super) fn wake(&self) {
        self.flags.wake.1.notify_all();
    }

    /// Stops the background learner (the agent is being deleted).
    pub fn stop(&self) {
        self.flags.stopped.store(true, Ordering::Release);
        self.wake();
    }
}

/// Steps the agent would hold in unfinished episodes after storing `steps`.
fn staged_after(agent: &Agent, steps: &[PushedStep]) -> usize {
    let mut open: HashMap<u64, usize> = HashMap::new();
    for s in steps {
        let n = open
            .entry(s.env_id)
            .or_insert_with(|| agent.staged_for(s.env_id));
        *n = if s.terminated || s.truncated {
            0
        } else {
            *n + 1
        };
    }
    let before: usize = open.keys().map(|&e| agent.staged_for(e)).sum();
    agent.staged_steps() - before + open.values().sum::<usize>()
}

/// `steps` with the agent's states as observations: the raw proprio and the frozen
/// encoder's features of the step's images ([`Agent::encode_states`]), every `obs` and
/// every final `next_obs` of a push in one encoder call; the images are dropped. The
/// `next_obs` of a step that does not end its episode is never stored (the stager keeps
/// only an episode's final one), so it gets zero features.
fn encode_pushed(agent: &Agent, steps: &[PushedStep]) -> Result<Vec<PushedStep>> {
    let cams = agent.cfg.vision.cameras.len();
    let ends = |s: &&PushedStep| !s.next_images.is_empty();
    // Rows: every obs in order, then the final next_obs in order.
    let obs: Vec<f32> = steps
        .iter()
        .flat_map(|s| &s.obs)
        .chain(steps.iter().filter(ends).flat_map(|s| &s.next_obs))
        .copied()
        .collect();
    let views: Vec<Vec<u8>> = (0..cams)
        .map(|c| {
            steps
                .iter()
                .flat_map(|s| &s.images[c])
                .chain(steps.iter().filter(ends).flat_map(|s| &s.next_images[c]))
                .copied()
                .collect()
        })
        .collect();
    let views: Vec<&[u8]> = views.iter().map(Vec::as_slice).collect();
    let states = agent.encode_states(&obs, &views)?;
    let d = agent.cfg.state_dim();
    let (now, finals) = states.split_at(steps.len() * d);
    let mut finals = finals.chunks_exact(d);
    Ok(steps
        .iter()
        .zip(now.chunks_exact(d))
        .map(|(s, st)| {
            let next_obs = if s.next_images.is_empty() {
                let mut unused = s.next_obs.clone();
                unused.resize(d, 0.0);
                unused
            } else {
                finals.next().map_or_else(Vec::new, <[f32]>::to_vec)
            };
            // Field by field: `..s.clone()` would copy the images only to drop them.
            PushedStep {
                env_id: s.env_id,
                obs: st.to_vec(),
                action: s.action.clone(),
                reward: s.reward,
                terminated: s.terminated,
                truncated: s.truncated,
                next_obs,
                proposals: s.proposals.clone(),
                next_proposals: s.next_proposals.clone(),
                images: vec![],
                next_images: vec![],
            }
        })
        .collect())
}

/// The engine's view of a pushed step.
fn as_step(s: &PushedStep) -> Step<'_> {
    Step {
        obs: &s.obs,
        action: &s.action,
        reward: s.reward,
        terminated: s.terminated,
        truncated: s.truncated,
        next_obs: &s.next_obs,
        proposals: s.proposals.as_deref(),
        next_proposals: s.next_proposals.as_deref(),
    }
}

/// One gradient step, recorded in `record`.
pub(super) fn train_once(
    agent: &mut Agent,
    record: &parking_lot::Mutex<TrainRecord>,
) -> Result<Vec<(&'static str, f64)>> {
    let t0 = Instant::now();
    let named = agent.train_step()?.named();
    record
        .lock()
        .record(&named, t0.elapsed().as_micros() as f64);
    Ok(named)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_stored_seq_nos_are_duplicates() {
        // The first push of a session may use any value.
        assert!(!check_seq_no("s", None, 10).unwrap());
        let w = PushSession {
            first: 10,
            last: 12,
        };
        for stored in 10..=12 {
            assert!(check_seq_no("s", Some(&w), stored).unwrap(), "{stored}");
        }
        assert!(!check_seq_no("s", Some(&w), 13).unwrap());
        for never in [0, 9, 14, u64::MAX] {
            let e = check_seq_no("s", Some(&w), never).unwrap_err();
            assert!(matches!(e, DiceError::FailedPrecondition(_)), "{e}");
            let msg = e.to_string();
            assert!(
                msg.contains("10..=12") && msg.contains("expected 13"),
                "{msg}"
            );
            assert!(msg.contains(&format!("got {never}")), "{msg}");
        }
    }

    #[test]
    fn push_sessions_load_from_both_snapshot_formats() {
        let w = PushSession { first: 3, last: 7 };
        let text = serde_json::to_string(&w).unwrap();
        assert_eq!(serde_json::from_str::<PushSession>(&text).unwrap(), w);
        // Snapshots before the window was kept hold the last seq_no only.
        let old: PushSession = serde_json::from_str("7").unwrap();
        assert_eq!(old, PushSession { first: 0, last: 7 });
    }
}
