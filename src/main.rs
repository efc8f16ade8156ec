//! The `geogs` command line. Each subcommand is a thin shell over the library (`cli/`); errors
//! are printed once here, as `error: …` with exit status 2.

mod cli;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "geogs",
    version,
    about = "Online 3D Gaussian Splatting SLAM (GeoGS-SLAM)"
)]
struct Cli {
    /// Log lines on stderr: `text` (for people) or `json` (one JSON object a line, for log
    /// collectors). Either way client text inside a line is escaped and cannot start another.
    #[arg(long, global = true, value_enum, default_value_t = LogFormat::Text, env = "GEOGS_LOG_FORMAT")]
    log_format: LogFormat,
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
enum LogFormat {
    Text,
    Json,
}

#[derive(Subcommand)]
enum Command {
    /// Evaluate trajectories (ATE, RPE) and renders (PSNR, SSIM).
    #[command(subcommand)]
    Eval(cli::eval::EvalCommand),
    /// Inspect datasets.
    #[command(subcommand)]
    Dataset(cli::eval::DatasetCommand),
    /// Run the SLAM pipeline over a dataset (default: the embedded 60-frame ICL-NUIM sample).
    Run(cli::pipeline::RunArgs),
    /// The main job: start the server in this process, stream a dataset (default: the
    /// embedded sample) over gRPC, fetch the trajectory, a novel view, the map and the log
    /// over REST into --out, and print ATE, PSNR and timings.
    Demo(cli::pipeline::DemoArgs),
    /// Benchmarks (print figures; record them in BENCHMARKS.md).
    #[command(subcommand)]
    Bench(cli::pipeline::BenchCommand),
    /// Run the reconstruction server (gRPC `geogs.v1.Reconstruction`, health, reflection; REST
    /// with --http).
    Serve(cli::service::ServeArgs),
    /// Stream a dataset to a server as one session and print the per-frame results.
    Stream(cli::service::StreamArgs),
    /// Re-run a session from its MCAP log (also a log cut short by a crash); writes what
    /// `geogs run` writes.
    Replay(cli::pipeline::ReplayArgs),
    /// Fit a Gaussian map to one image from a fixed camera; writes render.png and map.ply.
    Fit(cli::pipeline::FitArgs),
    /// Convert a trajectory between TUM, KITTI, Open3D .log and JSON.
    Convert(cli::eval::ConvertArgs),
    /// Check an ONNX export of a learned prior (VGGT, MegaLoc) on your own frames.
    #[command(subcommand)]
    Prior(cli::prior::PriorCommand),
    /// Show the pipeline configuration a run would get (preset and --pipeline-config).
    #[command(subcommand)]
    Config(cli::config::ConfigCommand),
}

fn run(cli: Cli) -> anyhow::Result<()> {
    use cli::{eval, pipeline, prior, service};
    match cli.command {
        Command::Eval(c) => eval::eval(c),
        Command::Dataset(c) => eval::dataset(c),
        Command::Run(a) => pipeline::run(a),
        Command::Demo(a) => pipeline::demo(a),
        Command::Bench(c) => pipeline::bench(c),
        Command::Serve(a) => service::serve(a),
        Command::Stream(a) => service::stream(a),
        Command::Replay(a) => pipeline::replay(a),
        Command::Fit(a) => pipeline::fit(a),
        Command::Convert(a) => eval::convert(a),
        Command::Prior(c) => prior::prior(c),
        Command::Config(c) => cli::config::config(c),
    }
}

fn main() -> ExitCode {
    // Mesa's implicit Vulkan device-select layer probes Wayland when the instance is created
    // and, on a headless server (no XDG_RUNTIME_DIR), prints two "error: XDG_RUNTIME_DIR is
    // invalid" lines that are not errors. wgpu picks the adapter itself, so the layer adds
    // nothing there; switch it off unless the user chose. Set before any thread exists.
    if std::env::var_os("XDG_RUNTIME_DIR").is_none()
        && std::env::var_os("NODEVICE_SELECT").is_none()
    {
        std::env::set_var("NODEVICE_SELECT", "1");
    }
    // Logs go to stderr (stdout stays for results and `--json`), above a progress bar while one
    // is drawn; RUST_LOG refines the filter.
    let cli = Cli::parse();
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn,geogs=info"));
    let builder = tracing_subscriber::fmt().with_env_filter(filter);
    match cli.log_format {
        LogFormat::Text => {
            let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
            builder
                .with_writer(cli::progress::LogWriter { ansi })
                .with_ansi(ansi)
                .init()
        }
        LogFormat::Json => builder
            .json()
            .with_writer(cli::progress::LogWriter { ansi: false })
            .with_ansi(false)
            .init(),
    }
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", error_chain(&e));
            ExitCode::from(2)
        }
    }
}

/// The error and its causes joined by ": ", as anyhow's `{:#}` does, less a cause whose text
/// the message before it already ends with: the library's errors carry their source in their
/// own message (so that gRPC and problem+json, which show one message, keep the cause) and
/// also return it as `source()`, which `{:#}` would print twice.
fn error_chain(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if out.is_empty() {
            out = text;
        } else if !out.ends_with(&text) {
            out = format!("{out}: {text}");
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    /// A cause already in its error's message is printed once; context and causes that add
    /// something are all kept, in order.
    #[test]
    fn error_chain_prints_each_cause_once() {
        let io = || std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
        let e = anyhow::Error::new(geogs::trajectory::TrajectoryError::Io {
            path: "ref.tum".into(),
            source: io(),
        });
        assert_eq!(
            super::error_chain(&e),
            "cannot read trajectory ref.tum: no such file"
        );
        let e = anyhow::Error::new(io()).context("reading the reference");
        assert_eq!(
            super::error_chain(&e),
            "reading the reference: no such file"
        );
    }

    /// Every argument of every subcommand says what it is for in `--help`.
    #[test]
    fn every_flag_has_help_text() {
        fn walk(cmd: &clap::Command, path: &str, missing: &mut Vec<String>) {
            for a in cmd.get_arguments() {
                let builtin = matches!(a.get_id().as_str(), "help" | "version");
                if !builtin && a.get_help().is_none() && a.get_long_help().is_none() {
                    missing.push(format!("{path} {}", a.get_id()));
                }
            }
            for sub in cmd.get_subcommands() {
                walk(sub, &format!("{path} {}", sub.get_name()), missing);
            }
        }
        let mut missing = Vec::new();
        walk(&super::Cli::command(), "geogs", &mut missing);
        assert!(missing.is_empty(), "arguments without help: {missing:#?}");
    }
}
