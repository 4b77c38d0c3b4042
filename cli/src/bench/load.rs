//! `dice bench load`: many concurrent clients with mixed traffic (Act, PushTransitions,
//! Train) against a running server for a set time; counts requests and errors by code,
//! latency percentiles per kind, and the server's resident memory over the run.

use super::serve::builtin_agent;
use anyhow::{Context, Result};
use dice_client::{act_request, pb, AgentClient, ConnectOptions, Transitions};
use serde::Serialize;
use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Settings of a load run.
#[derive(Debug, Clone)]
pub struct LoadOptions {
    /// Server address.
    pub server: String,
    /// Token and TLS.
    pub connect: ConnectOptions,
    /// Concurrent clients.
    pub clients: usize,
    /// Timed seconds.
    pub seconds: f64,
    /// Server process id, for its RSS (`/proc/PID/status`); 0 skips.
    pub server_pid: u32,
    /// Replay capacity of the agent (small, so the run fills it and RSS must level off).
    pub replay_capacity: usize,
    /// Trailing seconds over which the RSS trend is fitted (cut to the part with the replay
    /// full when that is shorter).
    pub rss_window_s: f64,
    /// A progress bar on stderr.
    pub progress: bool,
    /// Seed.
    pub seed: u64,
}

/// Latency summary of one kind of request.
#[derive(Debug, Clone, Serialize)]
pub struct KindReport {
    /// Requests that succeeded.
    pub ok: u64,
    /// Median latency, ms.
    pub p50_ms: f64,
    /// 99th-percentile latency, ms.
    pub p99_ms: f64,
}

/// The run's result (the last line of `bench/load.sh`).
#[derive(Debug, Clone, Serialize)]
pub struct LoadReport {
    /// Concurrent clients.
    pub clients: usize,
    /// Timed seconds.
    pub seconds: f64,
    /// Requests sent.
    pub requests: u64,
    /// Failed requests by gRPC code name.
    pub errors: BTreeMap<String, u64>,
    /// All requests: median latency, ms.
    pub p50_ms: f64,
    /// All requests: 99th-percentile latency, ms.
    pub p99_ms: f64,
    /// Per kind (act, push, train).
    pub kinds: BTreeMap<String, KindReport>,
    /// Server RSS at the start, end and peak, MiB (0 when unknown).
    pub rss_start_mib: f64,
    /// See `rss_start_mib`.
    pub rss_end_mib: f64,
    /// See `rss_start_mib`.
    pub rss_max_mib: f64,
    /// RSS once the replay was full, first and last sample, MiB (flat is the target).
    pub rss_full_first_mib: f64,
    /// See `rss_full_first_mib`.
    pub rss_full_last_mib: f64,
    /// Seconds of the trailing window the RSS trend was fitted over (replay full in all of
    /// it; 0 when the replay never filled).
    pub rss_window_s: f64,
    /// Least-squares slope of RSS over that window, MiB per minute.
    pub rss_slope_mib_per_min: f64,
    /// The fitted change over the window as a percentage of its mean RSS (flat within 2%
    /// is the soak target).
    pub rss_window_change_pct: f64,
    /// Online transitions at the end (== capacity when the replay filled).
    pub online_transitions: u64,
    /// Gradient steps taken during the run.
    pub grad_steps: u64,
}

/// Resident set size of `pid` in MiB, from `/proc`.
pub fn rss_mib(pid: u32) -> f64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|kb| kb.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

#[derive(Default)]
struct Tally {
    latency: BTreeMap<&'static str, Vec<f64>>,
    errors: BTreeMap<String, u64>,
    requests: u64,
}

/// Least-squares slope of `y` over `x` (0 with fewer than two distinct `x`).
fn slope(points: &[(f64, f64)]) -> f64 {
    let n = points.len() as f64;
    let (mx, my) = points
        .iter()
        .fold((0.0, 0.0), |(a, b), (x, y)| (a + x / n, b + y / n));
    let (sxy, sxx) = points.iter().fold((0.0, 0.0), |(a, b), (x, y)| {
        (a + (x - mx) * (y - my), b + (x - mx) * (x - mx))
    });
    if sxx > 0.0 {
        sxy / sxx
    } else {
        0.0
    }
}

/// The RSS trend over the last `window` seconds of the samples `(t, rss, replay_full)`
/// that had the replay full: (seconds covered, slope MiB/min, change over them in % of
/// their mean).
fn rss_trend(samples: &[(f64, f64, bool)], window: f64) -> (f64, f64, f64) {
    let end = samples.last().map_or(0.0, |s| s.0);
    let tail: Vec<(f64, f64)> = samples
        .iter()
        .filter(|s| s.2 && s.0 >= end - window)
        .map(|s| (s.0, s.1))
        .collect();
    let (Some(first), Some(last)) = (tail.first(), tail.last()) else {
        return (0.0, 0.0, 0.0);
    };
    let covered = last.0 - first.0;
    let per_s = slope(&tail);
    let mean = tail.iter().map(|p| p.1).sum::<f64>() / tail.len() as f64;
    let pct = if mean > 0.0 {
        100.0 * per_s * covered / mean
    } else {
        0.0
    };
    (covered, per_s * 60.0, pct)
}

/// (p50, p99) of `v` (sorted in place); zeros when empty.
fn percentiles(v: &mut [f64]) -> (f64, f64) {
    if v.is_empty() {
        return (0.0, 0.0);
    }
    v.sort_by(f64::total_cmp);
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    (at(0.5), at(0.99))
}

/// Runs the load and reports; errors are counted, never fatal.
pub async fn bench_load(opts: &LoadOptions) -> Result<LoadReport> {
    let admin = AgentClient::connect_with(&opts.server, &opts.connect)
        .await
        .with_context(|| format!("connecting to {}", opts.server))?;
    let extra = [
        format!("replay.capacity={}", opts.replay_capacity),
        "learner.learning_starts=0".into(),
        format!("seed={}", opts.seed),
    ];
    let (agent, o, a) = builtin_agent(&admin, "builtin", &extra, true, opts.seed).await?;
    let g0 = admin
        .stats(&agent)
        .await?
        .counters
        .map_or(0, |c| c.grad_steps);
    let tally = Arc::new(std::sync::Mutex::new(Tally::default()));
    let start = Instant::now();
    let timed = Duration::from_secs_f64(opts.seconds);
    let rss_start = rss_mib(opts.server_pid);
    let mut tasks = Vec::new();
    for c in 0..opts.clients {
        let client = AgentClient::connect_with(&opts.server, &opts.connect).await?;
        let (agent, tally) = (agent.clone(), tally.clone());
        tasks.push(tokio::spawn(async move {
            let mut x = (c as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
            let mut next = move || {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                (x % 10_000) as f32 / 10_000.0
            };
            let mut t_in_episode = 0;
            while start.elapsed() < timed {
                let roll = next();
                let obs: Vec<f32> = (0..o).map(|_| next() - 0.5).collect();
                let t0 = Instant::now();
                let (kind, result) = if roll < 0.75 {
                    let req = act_request(&agent, &obs, o, pb::ActMode::BestOfN, None);
                    ("act", client.act(req).await.map(|_| ()))
                } else if roll < 0.98 {
                    let mut tr = Transitions::new(o, a);
                    for _ in 0..4 {
                        t_in_episode += 1;
                        let done = t_in_episode == 25;
                        if done {
                            t_in_episode = 0;
                        }
                        let act: Vec<f32> = (0..a).map(|_| next() * 2.0 - 1.0).collect();
                        let next_obs: Vec<f32> = (0..o).map(|_| next() - 0.5).collect();
                        tr.push_step(
                            c as i64,
                            &obs,
                            &act,
                            f32::from(u8::from(done)),
                            done,
                            false,
                            &next_obs,
                        );
                    }
                    ("push", client.push(&agent, &tr).await.map(|_| ()))
                } else {
                    ("train", client.train(&agent, 1).await.map(|_| ()))
                };
                let ms = t0.elapsed().as_secs_f64() * 1e3;
                let mut t = tally.lock().unwrap_or_else(|e| e.into_inner());
                t.requests += 1;
                match result {
                    Ok(()) => t.latency.entry(kind).or_default().push(ms),
                    Err(e) => {
                        let code = e
                            .code()
                            .map_or("TRANSPORT".to_string(), |c| format!("{c:?}"));
                        *t.errors.entry(code).or_default() += 1;
                    }
                }
            }
        }));
    }
    // Sample RSS each second, with whether the replay is full.
    let bar = if opts.progress {
        indicatif::ProgressBar::new(opts.seconds.ceil() as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template("load {bar:30} {pos}/{len} s {msg}")
            .expect("static template. This is a bug."),
    );
    let mut rss = vec![(0.0, rss_start, false)];
    while start.elapsed() < timed {
        bar.set_position(start.elapsed().as_secs());
        if let Some(&(_, mib, full)) = rss.last() {
            let requests = tally.lock().map_or(0, |t| t.requests);
            bar.set_message(format!(
                "{requests} requests, RSS {mib:.0} MiB{}",
                if full { ", replay full" } else { "" }
            ));
        }
        tokio::time::sleep(Duration::from_secs(1)).await;
        let full = admin
            .stats(&agent)
            .await
            .map(|s| s.online_transitions as usize >= opts.replay_capacity)
            .unwrap_or(false);
        rss.push((
            start.elapsed().as_secs_f64(),
            rss_mib(opts.server_pid),
            full,
        ));
    }
    bar.finish_and_clear();
    for t in tasks {
        t.await.context("client task")?;
    }
    let stats = admin.stats(&agent).await?;
    let rss_end = rss_mib(opts.server_pid);
    let full: Vec<f64> = rss.iter().filter(|r| r.2).map(|r| r.1).collect();
    let (rss_window_s, rss_slope_mib_per_min, rss_window_change_pct) =
        rss_trend(&rss, opts.rss_window_s);
    let mut t = tally.lock().unwrap_or_else(|e| e.into_inner());
    let mut all: Vec<f64> = t.latency.values().flatten().copied().collect();
    let (p50_ms, p99_ms) = percentiles(&mut all);
    let kinds = t
        .latency
        .iter_mut()
        .map(|(k, v)| {
            let (p50_ms, p99_ms) = percentiles(v);
            let ok = v.len() as u64;
            (k.to_string(), KindReport { ok, p50_ms, p99_ms })
        })
        .collect();
    Ok(LoadReport {
        clients: opts.clients,
        seconds: opts.seconds,
        requests: t.requests,
        errors: t.errors.clone(),
        p50_ms,
        p99_ms,
        kinds,
        rss_start_mib: rss_start,
        rss_end_mib: rss_end,
        rss_max_mib: rss.iter().map(|r| r.1).fold(rss_end, f64::max),
        rss_full_first_mib: full.first().copied().unwrap_or(0.0),
        rss_full_last_mib: full.last().copied().unwrap_or(0.0),
        rss_window_s,
        rss_slope_mib_per_min,
        rss_window_change_pct,
        online_transitions: stats.online_transitions,
        grad_steps: stats
            .counters
            .map_or(0, |c| c.grad_steps)
            .saturating_sub(g0),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_trend_is_fitted_over_the_trailing_window_with_the_replay_full() {
        // Growing 1 MiB/s while filling, then 100 MiB flat, then +0.1 MiB/s for the last 100 s.
        let mut s: Vec<(f64, f64, bool)> = (0..50).map(|t| (t as f64, t as f64, false)).collect();
        s.extend((50..200).map(|t| (t as f64, 100.0, true)));
        s.extend((200..=300).map(|t| (t as f64, 100.0 + 0.1 * (t - 200) as f64, true)));
        let (covered, per_min, pct) = rss_trend(&s, 100.0);
        assert_eq!(covered, 100.0);
        assert!((per_min - 6.0).abs() < 1e-9, "{per_min}");
        assert!((pct - 100.0 * 10.0 / 105.0).abs() < 1e-6, "{pct}");
        // A window longer than the full part is cut to it; the filling part never counts.
        let (covered, _, _) = rss_trend(&s, 1e6);
        assert_eq!(covered, 250.0);
        assert_eq!(rss_trend(&s[..50], 100.0), (0.0, 0.0, 0.0));
    }
}
