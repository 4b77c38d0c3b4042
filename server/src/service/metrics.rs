//! Prometheus metrics and the live dashboard, over plain HTTP (`dice serve --metrics-addr`).
//!
//! - `GET /metrics`: the OpenMetrics text format. Per RPC, measured by [`RpcMetricsLayer`] on
//!   the gRPC server: `dice_rpc_requests_total{method, code}` and the histogram
//!   `dice_rpc_duration_seconds{method}` (request received to the end of the response
//!   stream, so a streaming RPC counts its whole stream). Per agent, read when scraped
//!   ([`AgentCollector`]): steps, episodes, replay sizes, pushes, the learner's losses and
//!   diagnostics, Q of chosen chunks, act requests, queue depth, batch rows (a histogram)
//!   and latency quantiles.
//! - `GET /`: a self-contained dashboard page (no external assets) that polls
//!   `GET /api/history`: per agent, a time series sampled every [`SAMPLE_EVERY`] while the
//!   listener runs ([`History`]).
//!
//! Nothing here is on the act path: the collector reads the same snapshots as `GetStats`,
//! on a blocking thread, when scraped.

use crate::host::handle::AgentHandle;
use crate::host::registry::Registry;
use crate::host::stats::ROW_BUCKETS;
use axum::extract::State;
use axum::http::header;
use axum::response::{Html, IntoResponse};
use dice_proto::pb;
use http_body::{Body, Frame, SizeHint};
use prometheus_client::collector::Collector;
use prometheus_client::encoding::{DescriptorEncoder, EncodeLabelSet, EncodeMetric};
use prometheus_client::metrics::counter::{ConstCounter, Counter};
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::ConstGauge;
use prometheus_client::metrics::histogram::{exponential_buckets, Histogram};
use prometheus_client::metrics::MetricType;
use serde::Serialize;
use std::collections::{BTreeMap, HashMap, VecDeque};
use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{ready, Context, Poll};
use std::time::{Duration, Instant};

/// How often the dashboard's history takes a sample of every agent.
pub const SAMPLE_EVERY: Duration = Duration::from_secs(1);
/// Samples kept per agent (an hour at one per second).
const HISTORY_POINTS: usize = 3600;

/// Labels of `dice_rpc_requests_total`.
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct RpcLabels {
    method: String,
    code: &'static str,
}

/// Labels of `dice_rpc_duration_seconds`.
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct MethodLabels {
    method: String,
}

type DurationFamily = Family<MethodLabels, Histogram, fn() -> Histogram>;

/// Per-RPC counters and latency histograms, shared by every connection.
#[derive(Debug, Clone)]
pub struct RpcMetrics {
    requests: Family<RpcLabels, Counter>,
    duration: DurationFamily,
}

impl Default for RpcMetrics {
    fn default() -> Self {
        fn histogram() -> Histogram {
            // 100 us to about 52 s.
            Histogram::new(exponential_buckets(1e-4, 2.0, 20))
        }
        Self {
            requests: Family::default(),
            duration: Family::new_with_constructor(histogram as fn() -> Histogram),
        }
    }
}

impl RpcMetrics {
    fn record(&self, method: &str, code: tonic::Code, elapsed: Duration) {
        self.requests
            .get_or_create(&RpcLabels {
                method: method.to_string(),
                code: code_name(code),
            })
            .inc();
        self.duration
            .get_or_create(&MethodLabels {
                method: method.to_string(),
            })
            .observe(elapsed.as_secs_f64());
    }
}

/// The canonical upper-case name of a gRPC status code (`OK`, `INVALID_ARGUMENT`, ...).
pub fn code_name(code: tonic::Code) -> &'static str {
    use tonic::Code::*;
    match code {
        Ok => "OK",
        Cancelled => "CANCELLED",
        Unknown => "UNKNOWN",
        InvalidArgument => "INVALID_ARGUMENT",
        DeadlineExceeded => "DEADLINE_EXCEEDED",
        NotFound => "NOT_FOUND",
        AlreadyExists => "ALREADY_EXISTS",
        PermissionDenied => "PERMISSION_DENIED",
        ResourceExhausted => "RESOURCE_EXHAUSTED",
        FailedPrecondition => "FAILED_PRECONDITION",
        Aborted => "ABORTED",
        OutOfRange => "OUT_OF_RANGE",
        Unimplemented => "UNIMPLEMENTED",
        Internal => "INTERNAL",
        Unavailable => "UNAVAILABLE",
        DataLoss => "DATA_LOSS",
        Unauthenticated => "UNAUTHENTICATED",
    }
}

/// The `grpc-status` of a header or trailer map, if it has one.
fn status_in(h: &http::HeaderMap) -> Option<tonic::Code> {
    h.get("grpc-status")
        .map(|v| tonic::Code::from_bytes(v.as_bytes()))
}

/// Tower layer that counts every gRPC call by method and status code and times it. With
/// `None` the layer passes everything through untouched.
#[derive(Debug, Clone, Default)]
pub struct RpcMetricsLayer {
    metrics: Option<RpcMetrics>,
}

impl RpcMetricsLayer {
    /// A layer recording into `metrics` (`None`: metrics off).
    pub fn new(metrics: Option<RpcMetrics>) -> Self {
        Self { metrics }
    }
}

impl<S> tower::Layer<S> for RpcMetricsLayer {
    type Service = RpcMetricsService<S>;

    fn layer(&self, inner: S) -> Self::Service {
        RpcMetricsService {
            inner,
            metrics: self.metrics.clone(),
        }
    }
}

/// The service [`RpcMetricsLayer`] makes.
#[derive(Debug, Clone)]
pub struct RpcMetricsService<S> {
    inner: S,
    metrics: Option<RpcMetrics>,
}

type BoxFuture<T> = Pin<Box<dyn Future<Output = T> + Send>>;

impl<S, B, R> tower::Service<http::Request<B>> for RpcMetricsService<S>
where
    S: tower::Service<http::Request<B>, Response = http::Response<R>>,
    S::Future: Send + 'static,
    S::Error: 'static,
    R: 'static,
{
    type Response = http::Response<MeteredBody<R>>;
    type Error = S::Error;
    type Future = BoxFuture<Result<Self::Response, S::Error>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        let pending = self.metrics.clone().map(|rpc| Pending {
            rpc,
            method: method_label(req.uri().path()),
            start: Instant::now(),
        });
        let fut = self.inner.call(req);
        Box::pin(async move {
            let resp = fut.await?;
            // A call that failed before its first message answers "trailers-only": the
            // status is in the headers and the body is empty.
            let pending = match (pending, status_in(resp.headers())) {
                (Some(p), Some(code)) => {
                    p.finish(code);
                    None
                }
                (p, _) => p,
            };
            Ok(resp.map(|inner| MeteredBody { inner, pending }))
        })
    }
}

/// The `method` label of a request path: `dice.v1.Agent/Act`; any path outside this
/// server's services is `other`, so a client cannot grow the label set without bound.
fn method_label(path: &str) -> String {
    let m = path.trim_start_matches('/');
    let known = ["dice.v1.", "grpc.health.v1.", "grpc.reflection."];
    let valid = m.split_once('/').is_some_and(|(svc, name)| {
        known.iter().any(|k| svc.starts_with(k))
            && !name.is_empty()
            && name.chars().all(|c| c.is_ascii_alphanumeric())
    });
    if valid {
        m.to_string()
    } else {
        "other".to_string()
    }
}

/// A call in flight: recorded once, when its status is known.
struct Pending {
    rpc: RpcMetrics,
    method: String,
    start: Instant,
}

impl Pending {
    fn finish(self, code: tonic::Code) {
        self.rpc.record(&self.method, code, self.start.elapsed());
    }
}

pin_project_lite::pin_project! {
    /// A response body that records its call's status from the trailers (or `CANCELLED`
    /// when the client goes away before the end of the stream).
    pub struct MeteredBody<B> {
        #[pin]
        inner: B,
        pending: Option<Pending>,
    }

    impl<B> PinnedDrop for MeteredBody<B> {
        fn drop(this: Pin<&mut Self>) {
            if let Some(p) = this.project().pending.take() {
                p.finish(tonic::Code::Cancelled);
            }
        }
    }
}

impl<B: Body> Body for MeteredBody<B> {
    type Data = B::Data;
    type Error = B::Error;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
        let this = self.project();
        let frame = ready!(this.inner.poll_frame(cx));
        let code = match &frame {
            Some(Ok(f)) => f
                .trailers_ref()
                .map(|t| status_in(t).unwrap_or(tonic::Code::Ok)),
            Some(Err(_)) => Some(tonic::Code::Unknown),
            None => Some(tonic::Code::Ok),
        };
        if let Some(code) = code {
            if let Some(p) = this.pending.take() {
                p.finish(code);
            }
        }
        Poll::Ready(frame)
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

/// One agent's numbers as of a scrape or a history sample.
struct AgentSnapshot {
    id: String,
    ready: bool,
    background: bool,
    stats: pb::AgentStats,
    queued: u64,
    rows_hist: crate::host::stats::Histogram,
    rows: u64,
}

fn snapshot(h: &AgentHandle) -> AgentSnapshot {
    use std::sync::atomic::Ordering;
    let stats = super::stats_of(h);
    let queued = h.batcher.queued();
    let act = h.batcher.stats.lock().unwrap_or_else(|e| e.into_inner());
    AgentSnapshot {
        id: h.id.clone(),
        ready: h.flags.ready.load(Ordering::Acquire),
        background: h.flags.background.load(Ordering::Acquire),
        stats,
        queued,
        rows_hist: act.rows_hist.clone(),
        rows: act.rows,
    }
}

/// Per-agent metrics, read from the registry when scraped.
pub struct AgentCollector {
    registry: Arc<Registry>,
}

impl std::fmt::Debug for AgentCollector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AgentCollector").finish_non_exhaustive()
    }
}

/// `[("agent", id), extra...]`.
fn labels<'a>(id: &'a str, extra: &[(&'static str, &'a str)]) -> Vec<(&'static str, &'a str)> {
    let mut v = vec![("agent", id)];
    v.extend_from_slice(extra);
    v
}

impl AgentCollector {
    fn gauge<'a>(
        enc: &mut DescriptorEncoder<'_>,
        name: &str,
        help: &str,
        rows: impl IntoIterator<Item = (Vec<(&'static str, &'a str)>, f64)>,
    ) -> Result<(), std::fmt::Error> {
        let mut m = enc.encode_descriptor(name, help, None, MetricType::Gauge)?;
        for (l, v) in rows {
            ConstGauge::new(v).encode(m.encode_family(&l)?)?;
        }
        Ok(())
    }

    fn counter<'a>(
        enc: &mut DescriptorEncoder<'_>,
        name: &str,
        help: &str,
        rows: impl IntoIterator<Item = (Vec<(&'static str, &'a str)>, u64)>,
    ) -> Result<(), std::fmt::Error> {
        let mut m = enc.encode_descriptor(name, help, None, MetricType::Counter)?;
        for (l, v) in rows {
            ConstCounter::new(v).encode(m.encode_family(&l)?)?;
        }
        Ok(())
    }
}

impl Collector for AgentCollector {
    fn encode(&self, mut enc: DescriptorEncoder) -> Result<(), std::fmt::Error> {
        let agents: Vec<AgentSnapshot> = self.registry.list().iter().map(|h| snapshot(h)).collect();
        let counters = |a: &AgentSnapshot| a.stats.counters.unwrap_or_default();
        let per = |f: &dyn Fn(&AgentSnapshot) -> u64| {
            agents
                .iter()
                .map(|a| (labels(&a.id, &[]), f(a)))
                .collect::<Vec<_>>()
        };
        let perf = |f: &dyn Fn(&AgentSnapshot) -> f64| {
            agents
                .iter()
                .map(|a| (labels(&a.id, &[]), f(a)))
                .collect::<Vec<_>>()
        };
        let e = &mut enc;
        Self::counter(
            e,
            "agent_env_steps",
            "Environment steps pushed.",
            per(&|a| counters(a).env_steps),
        )?;
        Self::gauge(
            e,
            "agent_vector_steps",
            "Vector steps (one act per env).",
            perf(&|a| counters(a).vector_steps),
        )?;
        Self::counter(
            e,
            "agent_grad_steps",
            "Gradient steps (critic updates).",
            per(&|a| counters(a).grad_steps),
        )?;
        Self::counter(
            e,
            "agent_actor_updates",
            "Actor updates.",
            per(&|a| counters(a).actor_updates),
        )?;
        Self::counter(
            e,
            "agent_episodes",
            "Online episodes committed to replay.",
            per(&|a| counters(a).episodes),
        )?;
        Self::counter(
            e,
            "agent_terminated_episodes",
            "Online episodes that ended by termination (success, in sparse-reward tasks).",
            per(&|a| counters(a).terminated_episodes),
        )?;
        Self::gauge(
            e,
            "agent_policy_version",
            "Version of the acting weights.",
            perf(&|a| counters(a).policy_version as f64),
        )?;
        Self::gauge(
            e,
            "agent_ready",
            "1 once the agent can act.",
            perf(&|a| f64::from(u8::from(a.ready))),
        )?;
        Self::gauge(
            e,
            "agent_background_training",
            "1 while the background learner is on.",
            perf(&|a| f64::from(u8::from(a.background))),
        )?;
        Self::gauge(
            e,
            "agent_replay_transitions",
            "Chunk transitions in replay, by buffer.",
            agents.iter().flat_map(|a| {
                [
                    (
                        labels(&a.id, &[("buffer", "demo")]),
                        a.stats.demo_transitions as f64,
                    ),
                    (
                        labels(&a.id, &[("buffer", "online")]),
                        a.stats.online_transitions as f64,
                    ),
                ]
            }),
        )?;
        Self::gauge(
            e,
            "agent_staged_steps",
            "Steps in open (unfinished) episodes.",
            perf(&|a| a.stats.staged_steps as f64),
        )?;
        Self::counter(
            e,
            "agent_pushed_steps",
            "Steps accepted by PushTransitions.",
            per(&|a| a.stats.pushed_steps),
        )?;
        Self::counter(
            e,
            "agent_duplicate_pushes",
            "Pushes acknowledged as duplicates.",
            per(&|a| a.stats.duplicate_pushes),
        )?;
        Self::gauge(
            e,
            "agent_learner",
            "The learner's losses and diagnostics, means over recent gradient steps, by name.",
            agents.iter().flat_map(|a| {
                a.stats
                    .losses
                    .iter()
                    .map(|(k, v)| (labels(&a.id, &[("name", k.as_str())]), *v))
            }),
        )?;
        Self::gauge(
            e,
            "agent_act_q",
            "Q of chosen chunks over recent act calls.",
            agents.iter().flat_map(|a| {
                [
                    (labels(&a.id, &[("stat", "mean")]), a.stats.q_mean),
                    (labels(&a.id, &[("stat", "min")]), a.stats.q_min),
                    (labels(&a.id, &[("stat", "max")]), a.stats.q_max),
                ]
            }),
        )?;
        Self::counter(
            e,
            "agent_act_requests",
            "Act requests answered.",
            per(&|a| a.stats.act_requests),
        )?;
        Self::counter(
            e,
            "agent_act_batches",
            "Batched forward passes.",
            per(&|a| a.stats.act_batches),
        )?;
        Self::counter(
            e,
            "agent_act_dropped",
            "Act requests dropped (caller gone or deadline passed).",
            per(&|a| a.stats.act_dropped),
        )?;
        Self::gauge(
            e,
            "agent_act_queue_depth",
            "Act requests waiting in the batcher.",
            perf(&|a| a.queued as f64),
        )?;
        {
            let mut m = e.encode_descriptor(
                "agent_act_batch_rows",
                "Observation rows per batched forward pass.",
                None,
                MetricType::Histogram,
            )?;
            for a in &agents {
                let l = labels(&a.id, &[]);
                let buckets: Vec<(f64, u64)> = ROW_BUCKETS
                    .iter()
                    .copied()
                    .chain([f64::INFINITY])
                    .zip(a.rows_hist.counts)
                    .collect();
                m.encode_family(&l)?
                    .encode_histogram::<prometheus_client::encoding::NoLabelSet>(
                        a.rows as f64,
                        a.rows_hist.count(),
                        &buckets,
                        None,
                    )?;
            }
        }
        let quantiles = |f: &dyn Fn(&AgentSnapshot) -> Option<pb::Latency>| {
            agents
                .iter()
                .flat_map(|a| {
                    let l = f(a).unwrap_or_default();
                    [
                        (labels(&a.id, &[("quantile", "0.5")]), l.p50_us * 1e-6),
                        (labels(&a.id, &[("quantile", "0.99")]), l.p99_us * 1e-6),
                    ]
                })
                .collect::<Vec<_>>()
        };
        Self::gauge(
            e,
            "agent_act_latency_seconds",
            "Act latency in the batcher (queued to replied) over the recent window.",
            quantiles(&|a| a.stats.act_latency),
        )?;
        Self::gauge(
            e,
            "agent_act_queue_seconds",
            "Time in the act queue over the recent window.",
            quantiles(&|a| a.stats.queue_latency),
        )?;
        Self::gauge(
            e,
            "agent_train_step_seconds",
            "Gradient step time over the recent window.",
            quantiles(&|a| a.stats.train_step_latency),
        )?;
        Ok(())
    }
}

/// One sample of one agent for the dashboard.
#[derive(Debug, Clone, Serialize)]
struct Point {
    /// Seconds since the metrics listener started.
    t: f64,
    env_steps: u64,
    grad_steps: u64,
    episodes: u64,
    terminated_episodes: u64,
    online_transitions: u64,
    losses: BTreeMap<String, f64>,
    q_mean: f64,
    act_requests: u64,
    act_p50_ms: f64,
    act_p99_ms: f64,
    act_batches: u64,
    act_rows: u64,
    queue_depth: u64,
    train_step_ms: f64,
}

/// Per-agent series sampled every [`SAMPLE_EVERY`].
#[derive(Debug, Default)]
pub struct History {
    agents: HashMap<String, AgentSeries>,
}

#[derive(Debug, Serialize)]
struct AgentSeries {
    ready: bool,
    background_training: bool,
    points: VecDeque<Point>,
}

#[derive(Serialize)]
struct HistoryJson<'a> {
    sample_every_s: f64,
    agents: BTreeMap<&'a str, &'a AgentSeries>,
}

impl History {
    fn sample(&mut self, t: f64, agents: Vec<AgentSnapshot>) {
        let live: std::collections::HashSet<&str> = agents.iter().map(|a| a.id.as_str()).collect();
        self.agents.retain(|id, _| live.contains(id.as_str()));
        for a in &agents {
            let c = a.stats.counters.unwrap_or_default();
            let lat = a.stats.act_latency.unwrap_or_default();
            let s = self
                .agents
                .entry(a.id.clone())
                .or_insert_with(|| AgentSeries {
                    ready: false,
                    background_training: false,
                    points: VecDeque::new(),
                });
            s.ready = a.ready;
            s.background_training = a.background;
            if s.points.len() == HISTORY_POINTS {
                s.points.pop_front();
            }
            s.points.push_back(Point {
                t,
                env_steps: c.env_steps,
                grad_steps: c.grad_steps,
                episodes: c.episodes,
                terminated_episodes: c.terminated_episodes,
                online_transitions: a.stats.online_transitions,
                losses: a
                    .stats
                    .losses
                    .iter()
                    .map(|(k, v)| (k.clone(), *v))
                    .collect(),
                q_mean: a.stats.q_mean,
                act_requests: a.stats.act_requests,
                act_p50_ms: lat.p50_us * 1e-3,
                act_p99_ms: lat.p99_us * 1e-3,
                act_batches: a.stats.act_batches,
                act_rows: a.rows,
                queue_depth: a.queued,
                train_step_ms: a.stats.train_step_latency.unwrap_or_default().p50_us * 1e-3,
            });
        }
    }

    fn to_json(&self) -> String {
        serde_json::to_string(&HistoryJson {
            sample_every_s: SAMPLE_EVERY.as_secs_f64(),
            agents: self.agents.iter().map(|(k, v)| (k.as_str(), v)).collect(),
        })
        .unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"))
    }
}

/// What the HTTP handlers share.
#[derive(Clone)]
struct HttpState {
    metrics: Arc<prometheus_client::registry::Registry>,
    history: Arc<Mutex<History>>,
}

/// The Prometheus registry for `rpc` and the agents of `registry`.
fn prometheus_registry(
    rpc: &RpcMetrics,
    registry: Arc<Registry>,
) -> prometheus_client::registry::Registry {
    let mut r = prometheus_client::registry::Registry::with_prefix("dice");
    r.register(
        "rpc_requests",
        "gRPC calls by method and status code",
        rpc.requests.clone(),
    );
    r.register(
        "rpc_duration_seconds",
        "gRPC call time, received to the end of the response stream",
        rpc.duration.clone(),
    );
    r.register_collector(Box::new(AgentCollector { registry }));
    r
}

async fn metrics_text(State(s): State<HttpState>) -> impl IntoResponse {
    let text = tokio::task::spawn_blocking(move || {
        let mut out = String::new();
        prometheus_client::encoding::text::encode(&mut out, &s.metrics).map(|()| out)
    })
    .await;
    match text {
        Ok(Ok(body)) => (
            http::StatusCode::OK,
            [(
                header::CONTENT_TYPE,
                "application/openmetrics-text; version=1.0.0; charset=utf-8",
            )],
            body,
        ),
        Ok(Err(e)) => (
            http::StatusCode::INTERNAL_SERVER_ERROR,
            [(header::CONTENT_TYPE, "text/plain; charset=utf-8")],
            format!("encoding the metrics failed: {e}"),
        ),
        Err(e) => (
            http::StatusCode::INTERNAL_SERVER_ERROR,
            [(header::CONTENT_TYPE, "text/plain; charset=utf-8")],
            format!("the metrics task failed: {e}"),
        ),
    }
}

async fn history_json(State(s): State<HttpState>) -> impl IntoResponse {
    let body = s
        .history
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .to_json();
    (
        [
            (header::CONTENT_TYPE, "application/json"),
            (header::CACHE_CONTROL, "no-store"),
        ],
        body,
    )
}

async fn dashboard() -> Html<&'static str> {
    Html(include_str!("dashboard.html"))
}

/// Serves `/metrics`, the dashboard and its history on `listener` until `shutdown`, taking
/// a history sample of every agent in `registry` every [`SAMPLE_EVERY`].
pub async fn serve_http(
    listener: tokio::net::TcpListener,
    rpc: RpcMetrics,
    registry: Arc<Registry>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let state = HttpState {
        metrics: Arc::new(prometheus_registry(&rpc, registry.clone())),
        history: Arc::new(Mutex::new(History::default())),
    };
    let history = state.history.clone();
    let sampler = tokio::spawn(async move {
        let start = Instant::now();
        let mut tick = tokio::time::interval(SAMPLE_EVERY);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        loop {
            tick.tick().await;
            let reg = registry.clone();
            let Ok(agents) = tokio::task::spawn_blocking(move || {
                reg.list().iter().map(|h| snapshot(h)).collect()
            })
            .await
            else {
                continue;
            };
            history
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .sample(start.elapsed().as_secs_f64(), agents);
        }
    });
    let app = axum::Router::new()
        .route("/", axum::routing::get(dashboard))
        .route("/metrics", axum::routing::get(metrics_text))
        .route("/api/history", axum::routing::get(history_json))
        .with_state(state);
    let res = axum::serve(listener, app)
        .with_graceful_shutdown(shutdown)
        .await;
    sampler.abort();
    res
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn method_labels_are_bounded_to_this_servers_services() {
        assert_eq!(method_label("/dice.v1.Agent/Act"), "dice.v1.Agent/Act");
        assert_eq!(
            method_label("/grpc.health.v1.Health/Check"),
            "grpc.health.v1.Health/Check"
        );
        for odd in [
            "/",
            "/x.y/Z",
            "/dice.v1.Agent/",
            "/dice.v1.Agent/a/b",
            "/wp-login.php",
        ] {
            assert_eq!(method_label(odd), "other", "{odd}");
        }
    }

    #[test]
    fn codes_have_their_canonical_names() {
        assert_eq!(code_name(tonic::Code::Ok), "OK");
        assert_eq!(code_name(tonic::Code::InvalidArgument), "INVALID_ARGUMENT");
        assert_eq!(
            code_name(tonic::Code::from_bytes(b"8")),
            "RESOURCE_EXHAUSTED"
        );
    }
}
