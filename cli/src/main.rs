//! The `dice` command line: `dice serve`, `dice serve-env`, `dice finetune`, `dice demos`,
//! `dice demo`, `dice bench`, `dice config`.

use anyhow::{Context, Result};
use bench::load::{bench_load, LoadOptions, ScrapeOptions};
use bench::serve::{bench_serve, ServeBenchOptions};
use clap::{Parser, Subcommand};
use dice_client::{run_finetune, FinetuneOptions};
use dice_server::bench::{bench_learner_case, CASES};
use dice_server::config::Config;
use dice_server::device::{describe, DeviceChoice};
use dice_server::host::batcher::BatchLimits;
use dice_server::service::env::EnvService;
use dice_server::service::{
    serve_agents, serve_agents_with_metrics, serve_env, settings::ServerSettings, shutdown_signal,
    ServeOptions,
};
use dice_server::train::{run_demo, DemoOptions};
use std::io::IsTerminal;
use std::path::PathBuf;

mod bench;

/// DICE-RL: finetune generative robot policies with a residual actor and a critic ensemble.
#[derive(Parser)]
#[command(name = "dice", version, about)]
struct Cli {
    /// Compute device.
    #[arg(long, value_enum, default_value = "cpu", global = true)]
    device: DeviceChoice,
    /// Intra-op threads for libtorch (0 = libtorch default).
    #[arg(long, default_value_t = 0, global = true)]
    threads: i32,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Pretrain, finetune and evaluate on a built-in task, end to end.
    Demo(DemoCmd),
    /// Serve the Agent service (plus grpc.health.v1 and reflection) until SIGINT/SIGTERM,
    /// then drain in-flight calls, snapshot durable agents and exit 0.
    Serve(ServeCmd),
    /// Serve a built-in task as the Env service.
    ServeEnv(ServeEnvCmd),
    /// Write expert demonstrations of a built-in task to a demo file.
    Demos(DemosCmd),
    /// Finetune against remote Env services: pretrain on demos, step every env
    /// concurrently with server-side background training, evaluate on fixed seeds.
    Finetune(FinetuneCmd),
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: BenchCmd,
    },
    /// Print the resolved config of a preset with overrides.
    Config(ConfigCmd),
}

/// Arguments of `dice demo`.
#[derive(clap::Args)]
struct DemoCmd {
    /// Task id.
    #[arg(long, default_value = "builtin")]
    task: String,
    /// Config preset.
    #[arg(long, default_value = "builtin")]
    preset: String,
    /// Overrides `section.key=value` (repeatable).
    #[arg(long = "set", short = 's')]
    overrides: Vec<String>,
    /// Master seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print the final report as one JSON line.
    #[arg(long)]
    json: bool,
    /// Save the finetuned agent here.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Hide progress bars.
    #[arg(long)]
    quiet: bool,
}

impl DemoCmd {
    fn run(self, device: tch::Device) -> Result<()> {
        let Self {
            task,
            preset,
            mut overrides,
            seed,
            json,
            checkpoint,
            quiet,
        } = self;
        overrides.insert(0, format!("task.name={task:?}"));
        overrides.insert(0, format!("seed={seed}"));
        let cfg = Config::resolve(&preset, &overrides).context("resolving the config")?;
        // Before the config is logged: an unknown task or a preset made for another one
        // fails first, in one line.
        dice_server::train::check_task_dims(&cfg).context("--task / --preset")?;
        tracing::info!(device = %describe(device), "config:\n{}", cfg.to_toml());
        let report = run_demo(
            &cfg,
            device,
            &DemoOptions {
                progress: !quiet,
                checkpoint,
            },
        )?;
        if !json {
            eprintln!(
                "prior {:.1}% -> finetuned {:.1}% on {} fixed seeds ({} env steps, {:.0} s)",
                report.prior_success * 100.0,
                report.finetuned_success * 100.0,
                report.eval_episodes,
                report.env_steps,
                report.wall_s
            );
        }
        println!("{}", serde_json::to_string(&report)?);
        Ok(())
    }
}

/// Arguments of `dice serve`.
#[derive(clap::Args)]
struct ServeCmd {
    /// Address to listen on (port 0 picks a free one; the bound address is printed).
    #[arg(long, default_value = "127.0.0.1:50051")]
    addr: String,
    /// Data folder: checkpoints go to DATA_DIR/checkpoints, durable agents to
    /// DATA_DIR/durable.
    #[arg(long, default_value = "dice-data")]
    data_dir: PathBuf,
    /// Server settings TOML: [auth] tokens and roles, [tls], [limits], [durability],
    /// [shutdown] (see `dice_server::service::settings`).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Rebuild the durable agents of this data folder (snapshot + log) before serving;
    /// implies `--data-dir DIR` and durability on.
    #[arg(long, value_name = "DIR", conflicts_with = "data_dir")]
    resume: Option<PathBuf>,
    /// Durability on (the same as `[durability] enabled = true`).
    #[arg(long)]
    durable: bool,
    /// Also serve Prometheus metrics (`/metrics`) and a live dashboard (`/`) over HTTP on
    /// this address (port 0 picks a free one; the bound address is printed after the
    /// `listening on` line). No auth or TLS: bind it to a private interface.
    #[arg(long, value_name = "HOST:PORT")]
    metrics_addr: Option<String>,
    #[command(flatten)]
    limits: ServeLimits,
}

impl ServeCmd {
    fn run(self, device: tch::Device) -> Result<()> {
        let Self {
            addr,
            data_dir,
            config,
            resume,
            durable,
            metrics_addr,
            limits,
        } = self;
        let mut settings = settings_from(config.as_deref())?;
        if let Some(m) = limits.max_message_bytes {
            settings.limits.max_message_bytes = m;
        }
        settings.durability.enabled |= durable;
        let mut opts = limits.options(resume.clone().unwrap_or(data_dir), device);
        opts.settings = settings;
        opts.resume = resume.is_some();
        check_writable(&opts.data_dir).context("--data-dir")?;
        tracing::info!(device = %describe(device), data_dir = %opts.data_dir.display(), "serving");
        tracing::debug!(?opts, "server options");
        runtime()?.block_on(async {
            let shutdown = shutdown_signal()?;
            let listener = bind(&addr).await?;
            let metrics = match &metrics_addr {
                Some(a) => Some(bind_metrics(a).await?),
                None => None,
            };
            serve_agents_with_metrics(listener, metrics, opts, shutdown).await
        })?;
        Ok(())
    }
}

/// Arguments of `dice serve-env`.
#[derive(clap::Args)]
struct ServeEnvCmd {
    /// Task id.
    #[arg(long, default_value = "builtin")]
    task: String,
    /// Address to listen on (port 0 picks a free one; the bound address is printed).
    #[arg(long, default_value = "127.0.0.1:50061")]
    addr: String,
    /// Server settings TOML, as for `dice serve`: its [auth] tokens (any valid token may
    /// step the env) and [tls] apply; the other sections do not concern an env.
    #[arg(long)]
    config: Option<PathBuf>,
}

impl ServeEnvCmd {
    fn run(self) -> Result<()> {
        let Self { task, addr, config } = self;
        let settings = settings_from(config.as_deref())?;
        // Checked before binding: an unknown task or bad settings fail before
        // `listening on` is printed.
        let env = EnvService::new(&task).context("--task")?;
        settings.auth().context("[auth] settings")?;
        settings.tls_config().context("[tls] settings")?;
        runtime()?.block_on(async {
            let shutdown = shutdown_signal()?;
            let listener = bind(&addr).await?;
            serve_env(listener, env, &settings, shutdown).await
        })?;
        Ok(())
    }
}

/// Arguments of `dice demos`.
#[derive(clap::Args)]
struct DemosCmd {
    /// Task id.
    #[arg(long, default_value = "builtin")]
    task: String,
    /// Successful episodes to keep (at least 1).
    #[arg(long, default_value_t = 30, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    episodes: usize,
    /// Expert action noise (std).
    #[arg(long, default_value_t = 0.5)]
    noise: f32,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output file (length-delimited dice.v1.Episode messages).
    #[arg(long)]
    out: PathBuf,
}

impl DemosCmd {
    fn run(self) -> Result<()> {
        let Self {
            task,
            episodes,
            noise,
            seed,
            out,
        } = self;
        let demos = dice_server::envs::collect_demos(&task, episodes, noise, seed, true)?;
        let eps: Vec<_> = demos
            .iter()
            .map(|d| {
                dice_proto::demos::episode(
                    &d.obs,
                    &d.actions,
                    &d.rewards,
                    d.terminated,
                    d.obs_dim,
                    d.act_dim,
                )
            })
            .collect();
        dice_proto::demos::write_episodes(&out, &eps)?;
        eprintln!("wrote {} episodes to {}", eps.len(), out.display());
        Ok(())
    }
}

/// Arguments of `dice finetune`.
#[derive(clap::Args)]
struct FinetuneCmd {
    /// Env service address (repeatable: one per simulator).
    #[arg(long = "env-endpoint", required = true)]
    env_endpoints: Vec<String>,
    /// Demo file (see `dice demos`).
    #[arg(long)]
    demos: PathBuf,
    /// Config preset.
    #[arg(long, default_value = "builtin")]
    preset: String,
    /// Overrides `section.key=value` (repeatable).
    #[arg(long = "set", short = 's')]
    overrides: Vec<String>,
    /// Online env steps over all endpoints.
    #[arg(long, default_value_t = 20_000)]
    env_steps: u64,
    /// Evaluation episodes for the prior and the finetuned policy (same seeds); 0 skips.
    #[arg(long, default_value_t = 0)]
    eval_episodes: usize,
    /// Master seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Agent service to use; without it one runs in this process.
    #[arg(long)]
    server: Option<String>,
    /// Bearer token for `--server` (default: $DICE_TOKEN).
    #[arg(long, env = "DICE_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// PEM CA of a TLS `--server` (connects with TLS when given).
    #[arg(long, value_name = "PEM")]
    tls_ca: Option<PathBuf>,
    /// Bearer token for every `--env-endpoint` (default: $DICE_ENV_TOKEN).
    #[arg(long, env = "DICE_ENV_TOKEN", hide_env_values = true)]
    env_token: Option<String>,
    /// PEM CA of TLS env endpoints (connects to them with TLS when given).
    #[arg(long, value_name = "PEM")]
    env_tls_ca: Option<PathBuf>,
    /// Data folder of the in-process server.
    #[arg(long, default_value = "dice-data")]
    data_dir: PathBuf,
    /// Save the finetuned agent under this checkpoint name.
    #[arg(long)]
    checkpoint: Option<String>,
    /// Print the report as one JSON line.
    #[arg(long)]
    json: bool,
    /// Hide progress bars.
    #[arg(long)]
    quiet: bool,
}

impl FinetuneCmd {
    fn run(self, device: tch::Device) -> Result<()> {
        let Self {
            env_endpoints,
            demos,
            preset,
            overrides,
            env_steps,
            eval_episodes,
            seed,
            server,
            token,
            tls_ca,
            env_token,
            env_tls_ca,
            data_dir,
            checkpoint,
            json,
            quiet,
        } = self;
        let report = runtime()?.block_on(async {
            let server = match server {
                Some(s) => s,
                None => {
                    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
                    let addr = listener.local_addr()?.to_string();
                    let opts = ServeLimits {
                        max_message_bytes: None,
                        max_batch_rows: 64,
                        max_wait_us: 2000,
                    }
                    .options(data_dir, device);
                    tokio::spawn(serve_agents(listener, opts, std::future::pending()));
                    addr
                }
            };
            run_finetune(&FinetuneOptions {
                server,
                env_endpoints,
                preset,
                overrides,
                demos,
                env_steps,
                eval_episodes,
                seed,
                checkpoint,
                progress: !quiet,
                connect: dice_client::ConnectOptions {
                    token,
                    tls: tls_ca
                        .map(dice_client::TlsOptions::with_ca_file)
                        .transpose()
                        .context("--tls-ca")?,
                },
                env_connect: dice_client::ConnectOptions {
                    token: env_token,
                    tls: env_tls_ca
                        .map(dice_client::TlsOptions::with_ca_file)
                        .transpose()
                        .context("--env-tls-ca")?,
                },
            })
            .await
        })?;
        if !json {
            eprintln!(
                "{} env steps over {} endpoints, {} grad steps, {:.0} s",
                report.env_steps,
                report.endpoints.len(),
                report.grad_steps,
                report.wall_s
            );
        }
        println!("{}", serde_json::to_string(&report)?);
        Ok(())
    }
}

/// Arguments of `dice config`.
#[derive(clap::Args)]
struct ConfigCmd {
    /// Preset name.
    #[arg(long, default_value = "default")]
    preset: String,
    /// Overrides `section.key=value`.
    #[arg(long = "set", short = 's')]
    overrides: Vec<String>,
}

impl ConfigCmd {
    fn run(self) -> Result<()> {
        let Self { preset, overrides } = self;
        print!("{}", Config::resolve(&preset, &overrides)?.to_toml());
        Ok(())
    }
}

/// Arguments of `dice bench learner`.
#[derive(clap::Args)]
struct BenchLearner {
    /// Comma-separated cases: cpu-small, cpu-ens, paper.
    #[arg(long, default_value = "cpu-small,cpu-ens,paper")]
    configs: String,
    /// Timed gradient steps per case (after one warm-up).
    #[arg(long, default_value_t = 5)]
    steps: usize,
    /// JSON lines instead of a table.
    #[arg(long)]
    json: bool,
}

impl BenchLearner {
    fn run(self) -> Result<()> {
        let Self {
            configs,
            steps,
            json,
        } = self;
        for name in configs.split(',').map(str::trim) {
            let case = CASES.iter().find(|c| c.name == name).with_context(|| {
                format!("unknown bench config {name:?}: expected cpu-small, cpu-ens or paper")
            })?;
            let r = bench_learner_case(*case, steps)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!(
                    "{:<10} step {:8.1} ms ({:6.2}/s, prior {:4.0}%)  cached {:7.1} ms (bf16 {:7.1} ms, {:4.2}x)  act1 {:6.2} ms  act64 {:7.2} ms (bf16 {:6.2} / {:7.2})  {:5.1} GFLOP/s of {:5.1}",
                    r.config, r.step_ms_median, r.steps_per_s, r.prior_share * 100.0, r.cached_step_ms_median,
                    r.cached_bf16_step_ms_median, r.bf16_vs_f32, r.act_ms_1, r.act_ms_64,
                    r.best_of_16_1_ms, r.best_of_16_64_ms, r.step_gflops, r.sgemm_gflops
                );
            }
        }
        Ok(())
    }
}

/// Arguments of `dice bench step`.
#[derive(clap::Args)]
struct BenchStep {
    /// Config preset.
    #[arg(long, default_value = "builtin")]
    preset: String,
    /// Overrides `section.key=value`.
    #[arg(long = "set", short = 's')]
    overrides: Vec<String>,
    /// Timed steps.
    #[arg(long, default_value_t = 20)]
    steps: usize,
}

impl BenchStep {
    fn run(self) -> Result<()> {
        let Self {
            preset,
            overrides,
            steps,
        } = self;
        let cfg = Config::resolve(&preset, &overrides)?;
        println!("{}", dice_server::bench::bench_config_step(&cfg, steps)?);
        Ok(())
    }
}

/// Arguments of `dice bench serve`.
#[derive(clap::Args)]
struct BenchServe {
    /// Agent preset.
    #[arg(long, default_value = "cpu-small")]
    preset: String,
    /// Comma-separated concurrent client counts.
    #[arg(long, default_value = "1,8,64")]
    clients: String,
    /// Candidates per state.
    #[arg(long, default_value_t = 16)]
    k: u32,
    /// Timed seconds per case.
    #[arg(long, default_value_t = 4.0)]
    seconds: f64,
    /// Folder for the shared checkpoint.
    #[arg(long, default_value = "runs/bench-serve")]
    data_dir: PathBuf,
    #[command(flatten)]
    limits: ServeLimits,
}

impl BenchServe {
    fn run(self, device: tch::Device) -> Result<()> {
        let Self {
            preset,
            clients,
            k,
            seconds,
            data_dir,
            limits,
        } = self;
        let clients = clients
            .split(',')
            .map(|c| c.trim().parse::<usize>())
            .collect::<std::result::Result<Vec<_>, _>>()
            .context("--clients: expected comma-separated counts like 1,8,64")?;
        let opts = ServeBenchOptions {
            preset,
            clients,
            k,
            seconds,
            limits: limits.options(data_dir.clone(), device).limits,
        };
        let report = runtime()?.block_on(bench_serve(&opts, &data_dir, device))?;
        for c in &report.cases {
            eprintln!(
                "{:>3} clients batching {:<5} {:8.1} actions/s  p50 {:7.2} ms  p99 {:7.2} ms  {:5.1} req/pass",
                c.clients, c.batching, c.actions_per_s, c.p50_ms, c.p99_ms, c.mean_batch_requests
            );
        }
        println!("{}", serde_json::to_string(&report)?);
        Ok(())
    }
}

/// Arguments of `dice bench load`.
#[derive(clap::Args)]
struct BenchLoad {
    /// Address of a running server. Without it, the bench starts its own `dice serve`
    /// (this binary, a scratch data folder, metrics on) and measures its RSS.
    #[arg(long)]
    server: Option<String>,
    /// libtorch threads of the server the bench starts (without `--server`).
    #[arg(long, default_value_t = 2)]
    server_threads: usize,
    /// Concurrent clients.
    #[arg(long, default_value_t = 64)]
    clients: usize,
    /// Timed seconds (`--duration` is the same).
    #[arg(long, alias = "duration", default_value_t = 120.0)]
    seconds: f64,
    /// Trailing seconds over which the RSS trend is fitted (the soak reports the
    /// last 20 minutes of a 30-minute run).
    #[arg(long, default_value_t = 1_200.0)]
    rss_window: f64,
    /// Process id of the `--server`, for its RSS (0: not measured; the bench's own
    /// server is always measured).
    #[arg(long, default_value_t = 0)]
    server_pid: u32,
    /// Replay capacity of the load agent (small, so the run fills it in about a
    /// minute under the rate limiter and RSS can be watched with the replay full).
    #[arg(long, default_value_t = 2_000)]
    replay_capacity: usize,
    /// Bearer token (default: $DICE_TOKEN).
    #[arg(long, env = "DICE_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Also scrape `http://HOST:PORT/metrics` (a server started with `--metrics-addr`;
    /// `--scrape` alone: the bench's own server) every `--scrape-every-ms`, during
    /// alternate `--scrape-phase-s` windows, and report the act p99 with and without
    /// scraping side by side.
    #[arg(long, value_name = "HOST:PORT", num_args = 0..=1, default_missing_value = "")]
    scrape: Option<String>,
    /// Milliseconds between scrapes while scraping (Prometheus' default interval is 15 s;
    /// 1,000 is a harsh case).
    #[arg(long, default_value_t = 1_000)]
    scrape_every_ms: u64,
    /// Length of the scrape-on and scrape-off windows, seconds.
    #[arg(long, default_value_t = 10.0)]
    scrape_phase_s: f64,
}

impl BenchLoad {
    fn run(self) -> Result<()> {
        let Self {
            server,
            server_threads,
            clients,
            seconds,
            rss_window,
            server_pid,
            replay_capacity,
            token,
            seed,
            scrape,
            scrape_every_ms,
            scrape_phase_s,
        } = self;
        // The bench's own server lives (and is killed, its folder removed) until the end.
        let (server, server_pid, scrape, _local) = match server {
            Some(addr) => {
                if scrape.as_deref() == Some("") {
                    anyhow::bail!("--scrape: expected HOST:PORT of the --server's metrics");
                }
                (addr, server_pid, scrape, None)
            }
            None => {
                let local = bench::LocalServer::start(server_threads)?;
                let scrape = scrape.map(|_| local.metrics_addr.clone());
                let addr = local.process.addr().to_string();
                (addr, local.process.id(), scrape, Some(local))
            }
        };
        let opts = LoadOptions {
            server,
            connect: dice_client::ConnectOptions { token, tls: None },
            clients,
            seconds,
            server_pid,
            replay_capacity,
            rss_window_s: rss_window,
            progress: std::io::stderr().is_terminal(),
            seed,
            scrape: scrape.map(|addr| ScrapeOptions {
                addr,
                every: std::time::Duration::from_millis(scrape_every_ms.max(1)),
                phase_s: scrape_phase_s.max(0.1),
            }),
        };
        let report = runtime()?.block_on(bench_load(&opts))?;
        println!("{}", serde_json::to_string(&report)?);
        Ok(())
    }
}

/// Arguments of `dice bench env`.
#[derive(clap::Args)]
struct BenchEnv {
    /// Steps to time.
    #[arg(long, default_value_t = 2_000_000)]
    steps: usize,
}

impl BenchEnv {
    fn run(self) -> Result<()> {
        let Self { steps } = self;
        let sps = dice_server::envs::bench_steps_per_s(steps);
        println!(
            "{}",
            serde_json::json!({ "task": "builtin", "steps_per_s": sps })
        );
        Ok(())
    }
}

/// Arguments of `dice bench vision`.
#[derive(clap::Args)]
struct BenchVision {
    /// Comma-separated ResNet-18 base widths (torchvision's is 64).
    #[arg(long, default_value = "16,32,64")]
    widths: String,
    /// Cameras, one encoder each.
    #[arg(long, default_value_t = 2)]
    cameras: usize,
    /// Image side.
    #[arg(long, default_value_t = 96)]
    image_size: usize,
    /// Crop side.
    #[arg(long, default_value_t = 84)]
    crop: usize,
    /// States in a pretraining batch (the paper's pixel batch is 64).
    #[arg(long, default_value_t = 64)]
    batch: usize,
    /// Timed runs per number (after one warm-up); medians are reported.
    #[arg(long, default_value_t = 5)]
    reps: usize,
}

impl BenchVision {
    fn run(self, device: tch::Device) -> Result<()> {
        let widths: Vec<usize> = self
            .widths
            .split(',')
            .map(|w| w.trim().parse().with_context(|| format!("--widths: {w:?}")))
            .collect::<Result<_>>()?;
        let rows = dice_server::bench::bench_vision(
            device,
            &widths,
            self.cameras,
            self.image_size,
            self.crop,
            self.batch,
            self.reps,
        )?;
        for r in rows {
            println!("{}", serde_json::to_string(&r)?);
        }
        Ok(())
    }
}

/// Message and batching limits of `dice serve`.
#[derive(clap::Args, Clone, Copy)]
struct ServeLimits {
    /// Largest message accepted and sent, bytes (overrides `[limits] max_message_bytes`).
    #[arg(long)]
    max_message_bytes: Option<usize>,
    /// Most observation rows per batched forward pass (1 turns batching off).
    #[arg(long, default_value_t = 64)]
    max_batch_rows: usize,
    /// Longest wait for more act requests after the first, microseconds (only after a
    /// forward pass that batched several requests: a lone caller starts at once).
    #[arg(long, default_value_t = 2000)]
    max_wait_us: u64,
}

impl ServeLimits {
    fn options(self, data_dir: PathBuf, device: tch::Device) -> ServeOptions {
        let mut opts = ServeOptions::new(
            data_dir,
            BatchLimits {
                max_rows: self.max_batch_rows.max(1),
                max_wait_us: self.max_wait_us,
            },
            device,
        );
        if let Some(m) = self.max_message_bytes {
            opts.settings.limits.max_message_bytes = m;
        }
        opts
    }
}

/// The `--config` settings file, or the defaults without one.
fn settings_from(config: Option<&std::path::Path>) -> Result<ServerSettings> {
    match config {
        Some(path) => {
            ServerSettings::from_file(path).with_context(|| format!("--config {}", path.display()))
        }
        None => Ok(ServerSettings::default()),
    }
}

/// Creates `dir` if needed and proves it writable, so a bad data folder fails at start-up
/// rather than at the first checkpoint.
fn check_writable(dir: &std::path::Path) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let probe = dir.join(format!(".write-probe-{}", std::process::id()));
    std::fs::write(&probe, b"").with_context(|| format!("{} is not writable", dir.display()))?;
    std::fs::remove_file(&probe).with_context(|| format!("removing {}", probe.display()))?;
    Ok(())
}

/// Binds `addr` and prints the bound address (the line scripts wait for).
async fn bind(addr: &str) -> Result<tokio::net::TcpListener> {
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .with_context(|| format!("binding {addr}"))?;
    println!("listening on {}", listener.local_addr()?);
    std::io::Write::flush(&mut std::io::stdout())?;
    Ok(listener)
}

/// Binds `--metrics-addr` and prints where the metrics and the dashboard are.
async fn bind_metrics(addr: &str) -> Result<tokio::net::TcpListener> {
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .with_context(|| format!("--metrics-addr: binding {addr}"))?;
    let a = listener.local_addr()?;
    println!("metrics on http://{a}/metrics, dashboard on http://{a}/");
    std::io::Write::flush(&mut std::io::stdout())?;
    Ok(listener)
}

/// Most threads running engine work (pushes, training, checkpoints) at once; more wait in
/// tokio's queue instead of each holding a thread (and its malloc arena).
const MAX_BLOCKING_THREADS: usize = 64;

fn runtime() -> Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .max_blocking_threads(MAX_BLOCKING_THREADS)
        .build()?)
}

/// glibc gives every thread that allocates its own arena (up to 8 per core), and the
/// server's many short-lived engine threads leave each one fragmented: under 64 clients
/// RSS measured 1.3 GiB with the default and 0.6-0.7 GiB with 2 arenas
/// (`bash bench/load.sh`). Four arenas keep contention low on the few cores we use.
/// `MALLOC_ARENA_MAX` in the environment still wins.
fn limit_malloc_arenas() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    if std::env::var_os("MALLOC_ARENA_MAX").is_none() {
        // SAFETY: mallopt only tunes the allocator; it is called before any other thread
        // exists.
        unsafe {
            libc::mallopt(libc::M_ARENA_MAX, 4);
        }
    }
}

/// libtorch's OpenMP runtime (libgomp) lets a worker thread that finished its share of an
/// op keep its core busy waiting for the next op. On a machine with as few cores as
/// processes that want them (2 cores shared by a learner, an act batcher and env
/// processes) those waits take the cores the others need: measured here, 3x the server
/// CPU per evaluation, and a gradient step beside another libtorch process 1-30x slower
/// (`dice bench step` 66 ms with passive waits against 88-2019 ms). libgomp reads
/// `OMP_WAIT_POLICY` once, when it is loaded, before `main`; so when the variable is unset,
/// `main` first re-executes this binary with `OMP_WAIT_POLICY=PASSIVE` (same PID and
/// arguments). Setting it (`ACTIVE` to spin) keeps the caller's choice.
fn passive_openmp() {
    #[cfg(unix)]
    if std::env::var_os("OMP_WAIT_POLICY").is_none() {
        use std::os::unix::process::CommandExt;
        if let Ok(exe) = std::env::current_exe() {
            let err = std::process::Command::new(exe)
                .args(std::env::args_os().skip(1))
                .env("OMP_WAIT_POLICY", "PASSIVE")
                .exec();
            eprintln!("dice: could not re-execute with OMP_WAIT_POLICY=PASSIVE ({err}); going on");
        }
    }
}

#[derive(Subcommand)]
enum BenchCmd {
    /// The DICE-RL gradient step and best-of-16 acting at the paper's shapes.
    Learner(BenchLearner),
    /// The gradient step of any preset (with overrides) on random replay data.
    Step(BenchStep),
    /// Act throughput and latency over loopback gRPC, batching on and off.
    Serve(BenchServe),
    /// Mixed load against a running server: concurrent clients sending Act, push and
    /// Train for a set time; errors by code, latency percentiles, server RSS.
    Load(BenchLoad),
    /// Built-in env steps per second.
    Env(BenchEnv),
    /// The image encoder of a pixel prior: encode 1 / 64 states, a pretraining batch.
    Vision(BenchVision),
}

fn main() -> Result<()> {
    passive_openmp();
    limit_malloc_arenas();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        // Colour codes only for a person at a terminal, not in piped logs.
        .with_ansi(std::io::stderr().is_terminal())
        .init();
    let cli = Cli::parse();
    if cli.threads > 0 {
        tch::set_num_threads(cli.threads);
    }
    let device = cli.device.resolve()?;
    match cli.cmd {
        Cmd::Demo(c) => c.run(device),
        Cmd::Serve(c) => c.run(device),
        Cmd::ServeEnv(c) => c.run(),
        Cmd::Demos(c) => c.run(),
        Cmd::Finetune(c) => c.run(device),
        Cmd::Config(c) => c.run(),
        Cmd::Bench { what } => match what {
            BenchCmd::Learner(c) => c.run(),
            BenchCmd::Step(c) => c.run(),
            BenchCmd::Serve(c) => c.run(device),
            BenchCmd::Load(c) => c.run(),
            BenchCmd::Env(c) => c.run(),
            BenchCmd::Vision(c) => c.run(device),
        },
    }
}
