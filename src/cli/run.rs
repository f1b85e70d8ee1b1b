//! `odbot run [--config PATH] [--set section.key=value]...`: the daemon, and
//! `odbot print-default-config`. Loads and checks the configuration (every problem listed,
//! exit status 2), sets up logging as the config says, and runs the daemon on a tokio
//! runtime until a signal or the end of the mission.

use super::CliError;
use crate::config::{Config, LogFormat, DEFAULT_CONFIG_TOML};
use crate::daemon::{self, DaemonError, Hooks, Outcome};
use std::path::Path;

/// Sets up `tracing` on stderr: the config's level (RUST_LOG wins) and format.
pub fn init_logging(level: &str, format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .or_else(|_| tracing_subscriber::EnvFilter::try_new(level))
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    // A second initialisation (tests calling the CLI in-process) is harmless: keep the first.
    let _ = match format {
        LogFormat::Json => builder.json().try_init(),
        LogFormat::Text => builder
            .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
            .try_init(),
    };
}

/// Loads the configuration for a command that reads one.
pub fn load_config(path: Option<&Path>, sets: &[String]) -> Result<Config, CliError> {
    Config::load(path, sets).map_err(|e| CliError::Input(e.into()))
}

pub fn run(path: Option<&Path>, sets: &[String]) -> Result<(), CliError> {
    let cfg = load_config(path, sets)?;
    init_logging(&cfg.log.level, cfg.log.format);
    let runtime = daemon_runtime()?;
    match runtime.block_on(daemon::run(cfg, Hooks::default())) {
        Ok(r) if r.outcome == Outcome::MissionComplete => {
            tracing::info!("mission complete: exiting");
            Ok(())
        }
        Ok(r) => {
            tracing::info!(reason = ?r.outcome, "stopped");
            Ok(())
        }
        Err(e) => Err(daemon_error(e)),
    }
}

/// The tokio runtime the daemon runs on (`run` and `record`).
pub fn daemon_runtime() -> Result<tokio::runtime::Runtime, CliError> {
    tokio::runtime::Builder::new_multi_thread()
        // The reactor only moves messages; the heavy work has its own threads.
        .worker_threads(2)
        .enable_all()
        .thread_name("odbot-rt")
        .build()
        .map_err(|e| CliError::Runtime(anyhow::anyhow!("tokio runtime: {e}")))
}

/// A daemon error as the CLI reports it: setup problems are exit 2, failures exit 1.
pub fn daemon_error(e: DaemonError) -> CliError {
    match e {
        DaemonError::Setup(m) => CliError::Input(anyhow::anyhow!(m)),
        DaemonError::Failed(m) => CliError::Runtime(anyhow::anyhow!(m)),
    }
}

pub fn print_default_config() -> Result<(), CliError> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    // A closed pipe (`| head`) is not an error worth a message.
    let _ = out.write_all(DEFAULT_CONFIG_TOML.as_bytes());
    Ok(())
}
