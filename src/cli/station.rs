//! `odbot station [--broker HOST:PORT] [--robot ID] [--listen ADDR] [--username U
//! --password-file F]`: the operator's web station (`crate::station`), until SIGINT/SIGTERM.

use super::CliError;
use crate::station::{self, StationSettings};
use anyhow::{anyhow, Context};
use std::net::SocketAddr;
use std::path::PathBuf;
use tokio_util::sync::CancellationToken;

#[derive(clap::Args, Debug)]
pub struct StationArgs {
    /// The robot's MQTT broker.
    #[arg(long, default_value = "127.0.0.1:1883", value_name = "HOST:PORT")]
    pub broker: String,
    /// The robot's id (`robot.id`; topics `odbot/<ID>/...`): `odbot2` in the robot template,
    /// `sim` in the built-in simulation.
    #[arg(long, default_value = "odbot2", value_name = "ID")]
    pub robot: String,
    /// Where the page is served. The default is this machine only: anyone who can open the
    /// page can drive the robot.
    #[arg(long, default_value = "127.0.0.1:8080", value_name = "ADDR")]
    pub listen: SocketAddr,
    /// MQTT user name (as the daemon's `mqtt.username`; e.g. `operator` with the example ACL).
    #[arg(long)]
    pub username: Option<String>,
    /// File whose first line is the MQTT password (as the daemon's `mqtt.password_file`).
    #[arg(long, value_name = "FILE")]
    pub password_file: Option<PathBuf>,
    /// Presence threshold drawn over the thumbnail and the trace (the robot's
    /// `avoidance.threshold`).
    #[arg(long, default_value_t = station::state::DEFAULT_THRESHOLD)]
    pub threshold: f64,
}

/// `HOST:PORT` (the host may be a name, an IPv4 address or a bracketed IPv6 address).
fn parse_broker(s: &str) -> Result<(String, u16), CliError> {
    let bad = || {
        CliError::Input(anyhow!(
            "--broker {s:?}: expected HOST:PORT, e.g. 127.0.0.1:1883"
        ))
    };
    let (host, port) = s.rsplit_once(':').ok_or_else(bad)?;
    let port: u16 = port.parse().map_err(|_| bad())?;
    let host = host.trim_start_matches('[').trim_end_matches(']');
    if host.is_empty() || port == 0 {
        return Err(bad());
    }
    Ok((host.to_string(), port))
}

fn password(args: &StationArgs) -> Result<Option<String>, CliError> {
    let Some(path) = &args.password_file else {
        return Ok(None);
    };
    if args.username.is_none() {
        return Err(CliError::Input(anyhow!("--password-file needs --username")));
    }
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("--password-file {}", path.display()))
        .map_err(CliError::Input)?;
    let first = text.lines().next().unwrap_or_default();
    Ok((!first.is_empty()).then(|| first.to_string()))
}

pub fn run(args: StationArgs) -> Result<(), CliError> {
    let (broker_host, broker_port) = parse_broker(&args.broker)?;
    if !(args.threshold.is_finite() && (0.0..=1.0).contains(&args.threshold)) {
        return Err(CliError::Input(anyhow!("--threshold must be in [0, 1]")));
    }
    let settings = StationSettings {
        broker_host,
        broker_port,
        robot_id: args.robot.clone(),
        listen: args.listen,
        username: args.username.clone(),
        password: password(&args)?,
        threshold: args.threshold,
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        // Moving messages only: one worker is plenty and leaves the laptop's cores alone.
        .worker_threads(1)
        .enable_all()
        .thread_name("odbot-station")
        .build()
        .map_err(|e| CliError::Runtime(anyhow!("tokio runtime: {e}")))?;
    runtime.block_on(async move {
        let cancel = CancellationToken::new();
        let on_signal = cancel.clone();
        tokio::spawn(async move {
            wait_for_signal().await;
            tracing::info!("station: stopping");
            on_signal.cancel();
        });
        station::run(settings, cancel, None)
            .await
            .map_err(|e| match e {
                station::StationError::Listen { .. } | station::StationError::RobotId(_) => {
                    CliError::Input(e.into())
                }
                other => CliError::Runtime(other.into()),
            })
    })
}

async fn wait_for_signal() {
    use tokio::signal::unix::{signal, SignalKind};
    match signal(SignalKind::terminate()) {
        Ok(mut term) => {
            tokio::select! {
                _ = term.recv() => {}
                _ = tokio::signal::ctrl_c() => {}
            }
        }
        Err(_) => {
            let _ = tokio::signal::ctrl_c().await;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn broker_addresses_parse_or_say_what_is_expected() {
        assert_eq!(
            parse_broker("127.0.0.1:1883").ok(),
            Some(("127.0.0.1".into(), 1883))
        );
        assert_eq!(
            parse_broker("robot.local:1884").ok(),
            Some(("robot.local".into(), 1884))
        );
        assert_eq!(parse_broker("[::1]:1883").ok(), Some(("::1".into(), 1883)));
        for bad in ["", "host", "host:", ":1883", "host:0", "host:99999"] {
            let e = parse_broker(bad)
                .err()
                .map(|e| e.to_string())
                .unwrap_or_default();
            assert!(e.contains("HOST:PORT"), "{bad}: {e}");
        }
    }
}
