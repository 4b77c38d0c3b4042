//! The `dice` command line: `dice demo`, `dice bench`, `dice config`.

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use dice_server::bench::{bench_learner_case, CASES};
use dice_server::config::Config;
use dice_server::device::{describe, DeviceChoice};
use dice_server::train::{run_demo, DemoOptions};
use std::path::PathBuf;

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
    Demo {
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
    },
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: BenchCmd,
    },
    /// Print the resolved config of a preset with overrides.
    Config {
        /// Preset name.
        #[arg(long, default_value = "default")]
        preset: String,
        /// Overrides `section.key=value`.
        #[arg(long = "set", short = 's')]
        overrides: Vec<String>,
    },
}

#[derive(Subcommand)]
enum BenchCmd {
    /// The DICE-RL gradient step and best-of-16 acting at the paper's shapes.
    Learner {
        /// Comma-separated cases: cpu-small, cpu-ens, paper.
        #[arg(long, default_value = "cpu-small,cpu-ens,paper")]
        configs: String,
        /// Timed gradient steps per case (after one warm-up).
        #[arg(long, default_value_t = 5)]
        steps: usize,
        /// JSON lines instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// The gradient step of any preset (with overrides) on random replay data.
    Step {
        /// Config preset.
        #[arg(long, default_value = "builtin")]
        preset: String,
        /// Overrides `section.key=value`.
        #[arg(long = "set", short = 's')]
        overrides: Vec<String>,
        /// Timed steps.
        #[arg(long, default_value_t = 20)]
        steps: usize,
    },
    /// Built-in env steps per second.
    Env {
        /// Steps to time.
        #[arg(long, default_value_t = 2_000_000)]
        steps: usize,
    },
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    if cli.threads > 0 {
        tch::set_num_threads(cli.threads);
    }
    let device = cli.device.resolve()?;
    match cli.cmd {
        Cmd::Demo {
            task,
            preset,
            mut overrides,
            seed,
            json,
            checkpoint,
            quiet,
        } => {
            overrides.insert(0, format!("task.name={task:?}"));
            overrides.insert(0, format!("seed={seed}"));
            let cfg = Config::resolve(&preset, &overrides).context("resolving the config")?;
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
        }
        Cmd::Bench {
            what:
                BenchCmd::Learner {
                    configs,
                    steps,
                    json,
                },
        } => {
            for name in configs.split(',').map(str::trim) {
                let case = CASES.iter().find(|c| c.name == name).with_context(|| {
                    format!("unknown bench config {name:?}: expected cpu-small, cpu-ens or paper")
                })?;
                let r = bench_learner_case(*case, steps)?;
                if json {
                    println!("{}", serde_json::to_string(&r)?);
                } else {
                    println!(
                        "{:<10} step {:8.1} ms ({:6.2}/s, prior {:4.0}%)  cached {:7.1} ms  act1 {:6.2} ms  act64 {:7.2} ms  {:5.1} GFLOP/s of {:5.1}",
                        r.config, r.step_ms_median, r.steps_per_s, r.prior_share * 100.0, r.cached_step_ms_median,
                        r.act_ms_1, r.act_ms_64, r.step_gflops, r.sgemm_gflops
                    );
                }
            }
        }
        Cmd::Bench {
            what:
                BenchCmd::Step {
                    preset,
                    overrides,
                    steps,
                },
        } => {
            let cfg = Config::resolve(&preset, &overrides)?;
            println!("{}", dice_server::bench::bench_config_step(&cfg, steps)?);
        }
        Cmd::Bench {
            what: BenchCmd::Env { steps },
        } => {
            let sps = dice_server::envs::bench_steps_per_s(steps);
            println!(
                "{}",
                serde_json::json!({ "task": "builtin", "steps_per_s": sps })
            );
        }
        Cmd::Config { preset, overrides } => {
            print!("{}", Config::resolve(&preset, &overrides)?.to_toml());
        }
    }
    Ok(())
}
