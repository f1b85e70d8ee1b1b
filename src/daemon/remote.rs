//! The operator's side of the wiring: the MQTT link (when `mqtt.enabled`) and the caller's
//! hook (`Hooks::remote`), merged into the one channel of [`RemoteInput`]s the control loop
//! reads. An e-stop from either engages the motor side's latch directly, before the loop
//! takes it (the link through its e-stop callback, the hook through `direct_estop`).

use super::tasks::Supervisor;
use super::tasks::Tracked;
use super::{DaemonError, RemoteInput};
use crate::config::Config;
use crate::control::{Command, Event, LocalFrame};
use crate::io::clock::Clock;
use crate::io::motor::orders::EstopLatch;
use crate::io::remote::telemetry::Telemetry;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use tokio::sync::{broadcast, mpsc, watch};
use tokio_util::sync::CancellationToken;

/// What the operator's side needs from the rest of the wiring.
pub(super) struct RemoteWiring<'a> {
    pub cfg: &'a Config,
    pub frame: &'a LocalFrame,
    pub events: &'a broadcast::Sender<Event>,
    pub estop: &'a EstopLatch,
    pub telemetry: watch::Receiver<Option<Telemetry>>,
    pub cancel: &'a CancellationToken,
    pub clock: Clock,
    /// The camera topic's thumbnails (with `mqtt.camera_enabled`).
    pub camera: Option<crate::io::remote::mqtt::CameraFeed>,
}

/// Starts the operator's inputs: the hook's forwarder with the direct e-stop, then (when
/// enabled) the MQTT link, both feeding one channel. The channel the loop reads (the hook's
/// alone without MQTT), `None` when there is neither.
pub(super) fn start(
    w: RemoteWiring<'_>,
    hook: Option<mpsc::Receiver<RemoteInput>>,
    sup: &mut Supervisor,
) -> Result<Option<mpsc::Receiver<RemoteInput>>, DaemonError> {
    let hook = hook.map(|rx| direct_estop(rx, w.estop.clone(), w.cancel, sup.tracked()));
    if !w.cfg.mqtt.enabled {
        return Ok(hook);
    }
    let settings = mqtt_settings(w.cfg)?;
    // Operator inputs: 64 deep; the link rejects commands ("controller busy") when full and
    // never drops an e-stop or a link change (see `RemoteLink::inputs`).
    let (tx, rx) = mpsc::channel(64);
    if let Some(hook) = hook {
        // The hook's inputs join MQTT's on the one channel the loop reads.
        forward_inputs(
            "remote-hook",
            hook,
            tx.clone(),
            w.cancel,
            sup.tracked(),
            |_| {},
        );
    }
    let m = &w.cfg.mqtt;
    tracing::info!(host = %m.host, port = m.port, robot = %w.cfg.robot.id, "MQTT remote link enabled");
    let link = MqttLink {
        settings,
        ctx: super::replay::decode_context(w.cfg, *w.frame),
        inputs: tx,
        events: w.events.subscribe(),
        clock: w.clock,
        cancel: w.cancel.clone(),
        camera: w.camera,
    };
    sup.task("mqtt", link.run(w.telemetry, w.estop.clone()));
    Ok(Some(rx))
}

/// The MQTT password: the first line of `mqtt.password_file`, or of the systemd credential
/// `mqtt.password_credential` in `credentials_dir` (`$CREDENTIALS_DIRECTORY`). An empty
/// first line is no password (the unit's `SetCredential=` default when /etc/odbot/mqtt-password
/// does not exist).
fn mqtt_password(
    m: &crate::config::MqttConfig,
    credentials_dir: Option<&Path>,
) -> Result<Option<String>, DaemonError> {
    let (key, path) = if !m.password_file.as_os_str().is_empty() {
        ("mqtt.password_file", m.password_file.clone())
    } else if !m.password_credential.is_empty() {
        let Some(dir) = credentials_dir else {
            if m.username.is_empty() {
                // No authentication configured: nothing needs the credential.
                return Ok(None);
            }
            return Err(DaemonError::Setup(format!(
                "mqtt.password_credential = {:?}: $CREDENTIALS_DIRECTORY is not set (not started by systemd with LoadCredential={}:...); set mqtt.password_file to run by hand",
                m.password_credential, m.password_credential
            )));
        };
        ("mqtt.password_credential", dir.join(&m.password_credential))
    } else {
        return Ok(None);
    };
    let text = std::fs::read_to_string(&path)
        .map_err(|e| DaemonError::Setup(format!("{key}: {}: {e}", path.display())))?;
    let first = text.lines().next().unwrap_or_default();
    Ok((!first.is_empty()).then(|| first.to_string()))
}

/// The MQTT link, ready to run.
struct MqttLink {
    settings: crate::io::remote::mqtt::MqttSettings,
    ctx: crate::io::remote::command::DecodeContext,
    inputs: mpsc::Sender<RemoteInput>,
    events: broadcast::Receiver<Event>,
    clock: Clock,
    cancel: CancellationToken,
    camera: Option<crate::io::remote::mqtt::CameraFeed>,
}

impl MqttLink {
    async fn run(self, telemetry: watch::Receiver<Option<Telemetry>>, estop: EstopLatch) {
        use crate::io::remote::mqtt::{run, RemoteLink};
        let clock = self.clock;
        let mut link = RemoteLink::new(self.inputs, telemetry, self.events)
            .with_clock(Arc::new(move || clock.now_ms()))
            .with_estop(Arc::new(move || estop.engage()));
        if let Some(camera) = self.camera {
            link = link.with_camera(camera);
        }
        if let Err(e) = run(self.settings, self.ctx, link, self.cancel).await {
            tracing::error!(error = %e, "MQTT link stopped");
        }
    }
}

/// The MQTT link's settings from `mqtt.*`, checked (a bad value is a setup error, exit 2).
fn mqtt_settings(cfg: &Config) -> Result<crate::io::remote::mqtt::MqttSettings, DaemonError> {
    let m = &cfg.mqtt;
    let credentials_dir = std::env::var_os("CREDENTIALS_DIRECTORY").map(PathBuf::from);
    let password = mqtt_password(m, credentials_dir.as_deref())?;
    let mut settings =
        crate::io::remote::mqtt::MqttSettings::new(cfg.robot.id.clone(), m.host.clone(), m.port);
    settings.socket_path = m.socket_path().map(Path::to_path_buf);
    settings.username = (!m.username.is_empty()).then(|| m.username.clone());
    settings.password = password;
    settings.telemetry_hz = m.telemetry_hz;
    settings.route_period_s = m.route_period_s;
    settings.keep_alive_s = m.keep_alive_s;
    settings.reconnect_min_ms = m.reconnect_min_ms;
    settings.reconnect_max_ms = m.reconnect_max_ms;
    settings.tls_ca_file = (!m.tls_ca_file.as_os_str().is_empty()).then(|| m.tls_ca_file.clone());
    settings
        .validate()
        .map_err(|e| DaemonError::Setup(format!("mqtt: {e}")))?;
    Ok(settings)
}

/// The operator hook's inputs, passed on in order, with the direct e-stop path: an e-stop
/// engages the motor side's latch as it goes by, before the control loop takes it.
fn direct_estop(
    hook: mpsc::Receiver<RemoteInput>,
    latch: EstopLatch,
    cancel: &CancellationToken,
    tracked: &mut Tracked,
) -> mpsc::Receiver<RemoteInput> {
    let (tx, rx) = mpsc::channel(64);
    forward_inputs("remote-estop", hook, tx, cancel, tracked, move |i| {
        if *i == RemoteInput::Command(Command::EstopEngage) {
            latch.engage();
        }
    });
    rx
}

/// Starts the task `name` that passes `rx`'s inputs on to `tx` in order, handing each to
/// `on_input` as it goes by. It ends when `rx` ends, when `tx`'s reader is gone, or on
/// `cancel`: the caller of a hook may hold its sender past the daemon's end, and shutdown
/// awaits the task through `tracked`. A full `tx` holds the input back until the loop makes
/// room, so nothing is dropped or reordered here (an e-stop's `on_input` has run by then).
fn forward_inputs(
    name: &'static str,
    mut rx: mpsc::Receiver<RemoteInput>,
    tx: mpsc::Sender<RemoteInput>,
    cancel: &CancellationToken,
    tracked: &mut Tracked,
    mut on_input: impl FnMut(&RemoteInput) + Send + 'static,
) {
    let cancel = cancel.clone();
    let forward = tokio::spawn(async move {
        loop {
            let input = tokio::select! {
                _ = cancel.cancelled() => return,
                i = rx.recv() => i,
            };
            let Some(i) = input else { return };
            on_input(&i);
            if tx.send(i).await.is_err() {
                return;
            }
        }
    });
    let work = forward.abort_handle();
    tracked.task(name, forward, work);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_mqtt_password_comes_from_the_file_or_the_systemd_credential() {
        let dir = std::env::temp_dir().join(format!("odbot-cred-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        std::fs::write(dir.join("mqtt-password"), "s3cret\nignored\n").expect("write");
        std::fs::write(dir.join("empty"), "").expect("write");
        let mut m = Config::default().mqtt;
        assert_eq!(
            m.password_credential, "mqtt-password",
            "the unit's credential"
        );
        m.password_credential.clear();
        assert_eq!(
            mqtt_password(&m, Some(&dir)).ok(),
            Some(None),
            "none configured"
        );

        m.password_credential = "mqtt-password".into();
        assert_eq!(
            mqtt_password(&m, Some(&dir)).ok(),
            Some(Some("s3cret".to_string())),
            "the credential's first line"
        );
        m.password_credential = "empty".into();
        assert_eq!(
            mqtt_password(&m, Some(&dir)).ok(),
            Some(None),
            "an empty credential (the unit's SetCredential= default) is no password"
        );
        // Run by hand (no $CREDENTIALS_DIRECTORY): fine without a user, an error naming the
        // key with one.
        assert_eq!(mqtt_password(&m, None).ok(), Some(None));
        m.username = "robot".into();
        let e = mqtt_password(&m, None)
            .expect_err("no credentials dir")
            .to_string();
        assert!(
            e.contains("mqtt.password_credential") && e.contains("CREDENTIALS_DIRECTORY"),
            "{e}"
        );
        m.password_credential = "missing".into();
        let e = mqtt_password(&m, Some(&dir))
            .expect_err("missing")
            .to_string();
        assert!(e.contains("missing"), "{e}");

        m.password_credential.clear();
        m.password_file = dir.join("mqtt-password");
        assert_eq!(
            mqtt_password(&m, None).ok(),
            Some(Some("s3cret".to_string())),
            "the password file's first line"
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
