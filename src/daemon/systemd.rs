//! The systemd notification protocol (`sd_notify`), without libsystemd: readiness, the
//! watchdog, stopping and a status line, sent as datagrams to `$NOTIFY_SOCKET`.
//!
//! The daemon makes one [`Notifier`] with [`Notifier::from_env`] at startup and clones it
//! into whoever reports: `ready()` once the camera, GPS and motor link are up, `watchdog()`
//! from the control loop on every tick that ran (at least every
//! [`Notifier::watchdog_ping_period`]: systemd kills and restarts a service whose loop has
//! stalled for `WatchdogSec=`), `status(..)` for `systemctl status`, and `stopping()` when
//! shutdown begins. Outside systemd (no `$NOTIFY_SOCKET`) the notifier is disabled and every
//! call is a no-op that succeeds, so the same binary runs on a laptop.
//!
//! Decisions:
//! - `$NOTIFY_SOCKET` is an absolute path or, starting with `@`, a Linux abstract socket
//!   name; anything else (a relative path, systemd's newer `vsock:` addresses) disables the
//!   notifier with a warning in the log.
//! - The socket is non-blocking: a full notification queue turns a ping into an error the
//!   caller logs, never a stall of the control loop (the next ping goes through).
//! - `WATCHDOG_USEC` counts only when `WATCHDOG_PID` is absent or names this process, as
//!   `sd_watchdog_enabled` does, so a child process does not feed its parent's watchdog.
//! - A status text is sent on one line (newlines become spaces), so it cannot inject other
//!   assignments into the datagram.
//! - The variables are left in the environment; the daemon starts no child processes.
//! - Not the `sd-notify` crate: its `notify` opens a new socket for every call and sends
//!   blocking, so a full notification queue would stall the control loop's watchdog ping;
//!   this module keeps one non-blocking socket for the process (read in sd-notify 0.4/0.5,
//!   2026-12-18).

use std::ffi::OsStr;
use std::io;
use std::os::unix::net::{SocketAddr, UnixDatagram};
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;
use thiserror::Error;

/// Why a notification could not be sent.
#[derive(Debug, Error)]
pub enum NotifyError {
    #[error("cannot send {message:?} to the systemd notification socket {socket}: {source}")]
    Send {
        message: String,
        socket: String,
        source: io::Error,
    },
}

/// Where notifications go: an open datagram socket and systemd's address.
struct Target {
    socket: UnixDatagram,
    addr: SocketAddr,
    /// `$NOTIFY_SOCKET` as given, for messages.
    name: String,
}

/// A handle on the service manager's notification socket; cheap to clone.
#[derive(Clone)]
pub struct Notifier {
    target: Option<Arc<Target>>,
    watchdog: Option<Duration>,
}

impl std::fmt::Debug for Notifier {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Notifier")
            .field("socket", &self.target.as_ref().map(|t| t.name.as_str()))
            .field("watchdog", &self.watchdog)
            .finish()
    }
}

impl Notifier {
    /// The notifier systemd's environment describes (`NOTIFY_SOCKET`, `WATCHDOG_USEC`,
    /// `WATCHDOG_PID`); disabled when not started by systemd with `Type=notify`.
    pub fn from_env() -> Notifier {
        let usec = std::env::var("WATCHDOG_USEC").ok();
        let pid = std::env::var("WATCHDOG_PID").ok();
        Self::from_vars(
            std::env::var_os("NOTIFY_SOCKET").as_deref(),
            usec.as_deref(),
            pid.as_deref(),
            std::process::id(),
        )
    }

    /// [`Notifier::from_env`] over given values (for tests and callers with their own
    /// environment); `own_pid` is what `WATCHDOG_PID` must name.
    pub fn from_vars(
        notify_socket: Option<&OsStr>,
        watchdog_usec: Option<&str>,
        watchdog_pid: Option<&str>,
        own_pid: u32,
    ) -> Notifier {
        let target = notify_socket
            .filter(|s| !s.is_empty())
            .and_then(|s| match connect(s) {
                Ok(t) => Some(Arc::new(t)),
                Err(reason) => {
                    tracing::warn!(notify_socket = %s.to_string_lossy(), %reason, "systemd notifications disabled");
                    None
                }
            });
        Notifier {
            target,
            watchdog: watchdog_interval(watchdog_usec, watchdog_pid, own_pid),
        }
    }

    /// A notifier that sends nothing (not under systemd).
    pub fn disabled() -> Notifier {
        Notifier {
            target: None,
            watchdog: None,
        }
    }

    /// Whether notifications are sent anywhere.
    pub fn is_enabled(&self) -> bool {
        self.target.is_some()
    }

    /// `READY=1`: startup is complete; systemd reports the service started.
    pub fn ready(&self) -> Result<(), NotifyError> {
        self.send("READY=1")
    }

    /// `WATCHDOG=1`: the control loop is alive.
    pub fn watchdog(&self) -> Result<(), NotifyError> {
        self.send("WATCHDOG=1")
    }

    /// `STOPPING=1`: shutdown has begun.
    pub fn stopping(&self) -> Result<(), NotifyError> {
        self.send("STOPPING=1")
    }

    /// `STATUS=...`: one line for `systemctl status`.
    pub fn status(&self, text: &str) -> Result<(), NotifyError> {
        let line: String = text
            .chars()
            .map(|c| if c == '\n' || c == '\r' { ' ' } else { c })
            .collect();
        self.send(&format!("STATUS={line}"))
    }

    /// The watchdog timeout systemd enforces (`WatchdogSec=`), when it applies to this
    /// process.
    pub fn watchdog_interval(&self) -> Option<Duration> {
        self.watchdog
    }

    /// How often to feed the watchdog: half its timeout, as sd_watchdog_enabled(3)
    /// recommends, so one late tick does not get the service killed.
    pub fn watchdog_ping_period(&self) -> Option<Duration> {
        self.watchdog.map(|d| d / 2)
    }

    fn send(&self, message: &str) -> Result<(), NotifyError> {
        let Some(t) = &self.target else {
            return Ok(());
        };
        t.socket
            .send_to_addr(message.as_bytes(), &t.addr)
            .map(|_| ())
            .map_err(|source| NotifyError::Send {
                message: message.to_owned(),
                socket: t.name.clone(),
                source,
            })
    }
}

/// The socket and address for a `$NOTIFY_SOCKET` value, or why it cannot be used.
fn connect(value: &OsStr) -> Result<Target, String> {
    let name = value.to_string_lossy().into_owned();
    let bytes = value.as_encoded_bytes();
    let addr = match bytes.first() {
        Some(b'@') => abstract_addr(&bytes[1..])?,
        Some(b'/') => SocketAddr::from_pathname(Path::new(value)).map_err(|e| e.to_string())?,
        _ => return Err("not an absolute path or an @abstract socket name".into()),
    };
    let socket = UnixDatagram::unbound().map_err(|e| e.to_string())?;
    socket.set_nonblocking(true).map_err(|e| e.to_string())?;
    Ok(Target { socket, addr, name })
}

#[cfg(any(target_os = "linux", target_os = "android"))]
fn abstract_addr(name: &[u8]) -> Result<SocketAddr, String> {
    #[cfg(target_os = "android")]
    use std::os::android::net::SocketAddrExt;
    #[cfg(target_os = "linux")]
    use std::os::linux::net::SocketAddrExt;
    SocketAddr::from_abstract_name(name).map_err(|e| e.to_string())
}

#[cfg(not(any(target_os = "linux", target_os = "android")))]
fn abstract_addr(_name: &[u8]) -> Result<SocketAddr, String> {
    Err("abstract sockets exist only on Linux".into())
}

/// `WATCHDOG_USEC` as a duration when it is a positive number and `WATCHDOG_PID` is
/// absent or `own_pid`.
fn watchdog_interval(usec: Option<&str>, pid: Option<&str>, own_pid: u32) -> Option<Duration> {
    let usec: u64 = usec?.trim().parse().ok().filter(|&u| u > 0)?;
    let ours = pid.is_none_or(|p| p.trim().parse::<u32>().ok() == Some(own_pid));
    if !ours {
        return None;
    }
    Some(Duration::from_micros(usec))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::ffi::OsString;
    use std::path::PathBuf;
    use std::sync::atomic::{AtomicU32, Ordering};

    /// A socket file in a fresh directory under the system temp dir, removed on drop.
    struct TempSocket {
        dir: PathBuf,
        path: PathBuf,
        socket: UnixDatagram,
    }

    impl TempSocket {
        fn new() -> Self {
            static N: AtomicU32 = AtomicU32::new(0);
            let dir = std::env::temp_dir().join(format!(
                "odbot-notify-{}-{}",
                std::process::id(),
                N.fetch_add(1, Ordering::Relaxed)
            ));
            std::fs::create_dir_all(&dir).unwrap();
            let path = dir.join("notify");
            let socket = UnixDatagram::bind(&path).unwrap();
            socket
                .set_read_timeout(Some(Duration::from_secs(5)))
                .unwrap();
            Self { dir, path, socket }
        }

        fn recv(&self) -> String {
            let mut buf = [0u8; 4096];
            let n = self.socket.recv(&mut buf).unwrap();
            String::from_utf8(buf[..n].to_vec()).unwrap()
        }
    }

    impl Drop for TempSocket {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }

    fn notifier_for(socket: &OsStr) -> Notifier {
        Notifier::from_vars(Some(socket), None, None, 1)
    }

    #[test]
    fn messages_arrive_at_a_path_socket_in_order() {
        let sock = TempSocket::new();
        let n = notifier_for(sock.path.as_os_str());
        assert!(n.is_enabled());
        n.ready().unwrap();
        n.watchdog().unwrap();
        n.status("tracking waypoint 2, presence 0.12").unwrap();
        n.stopping().unwrap();
        assert_eq!(sock.recv(), "READY=1");
        assert_eq!(sock.recv(), "WATCHDOG=1");
        assert_eq!(sock.recv(), "STATUS=tracking waypoint 2, presence 0.12");
        assert_eq!(sock.recv(), "STOPPING=1");
    }

    #[test]
    fn clones_share_the_socket() {
        let sock = TempSocket::new();
        let n = notifier_for(sock.path.as_os_str());
        let control_loop = n.clone();
        std::thread::spawn(move || control_loop.watchdog().unwrap())
            .join()
            .unwrap();
        assert_eq!(sock.recv(), "WATCHDOG=1");
    }

    #[test]
    fn a_status_cannot_inject_other_assignments() {
        let sock = TempSocket::new();
        let n = notifier_for(sock.path.as_os_str());
        n.status("camera lost\nREADY=1\r\nWATCHDOG=trigger")
            .unwrap();
        let got = sock.recv();
        assert_eq!(got, "STATUS=camera lost READY=1  WATCHDOG=trigger");
        assert_eq!(got.lines().count(), 1);
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn abstract_socket_names_start_with_an_at_sign() {
        use std::os::linux::net::SocketAddrExt;
        let name = format!("odbot-notify-test-{}", std::process::id());
        let addr = SocketAddr::from_abstract_name(name.as_bytes()).unwrap();
        let server = UnixDatagram::bind_addr(&addr).unwrap();
        server
            .set_read_timeout(Some(Duration::from_secs(5)))
            .unwrap();
        let n = notifier_for(OsStr::new(&format!("@{name}")));
        assert!(n.is_enabled());
        n.ready().unwrap();
        let mut buf = [0u8; 64];
        let len = server.recv(&mut buf).unwrap();
        assert_eq!(&buf[..len], b"READY=1");
    }

    #[test]
    fn without_systemd_every_call_is_a_successful_no_op() {
        for n in [
            Notifier::from_vars(None, None, None, 1),
            Notifier::from_vars(Some(OsStr::new("")), None, None, 1),
            Notifier::disabled(),
        ] {
            assert!(!n.is_enabled());
            n.ready().unwrap();
            n.watchdog().unwrap();
            n.status("x").unwrap();
            n.stopping().unwrap();
            assert_eq!(n.watchdog_interval(), None);
        }
    }

    #[test]
    fn unusable_socket_values_disable_the_notifier() {
        for value in ["relative/notify", "vsock:2:1234"] {
            let n = Notifier::from_vars(Some(OsStr::new(value)), None, None, 1);
            assert!(!n.is_enabled(), "{value}");
            n.ready().unwrap();
        }
    }

    #[test]
    fn a_vanished_socket_is_an_error_naming_it() {
        let sock = TempSocket::new();
        let n = notifier_for(sock.path.as_os_str());
        let path: OsString = sock.path.clone().into_os_string();
        drop(sock);
        let err = n.watchdog().unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("WATCHDOG=1"), "{msg}");
        assert!(msg.contains(&*path.to_string_lossy()), "{msg}");
    }

    #[test]
    fn the_watchdog_interval_honours_watchdog_pid() {
        let own = 4242;
        let iv = |usec, pid| Notifier::from_vars(None, usec, pid, own).watchdog_interval();
        assert_eq!(iv(Some("2000000"), None), Some(Duration::from_secs(2)));
        assert_eq!(
            iv(Some("2000000"), Some("4242")),
            Some(Duration::from_secs(2))
        );
        // Meant for another process (our parent, say): not ours to feed.
        assert_eq!(iv(Some("2000000"), Some("17")), None);
        assert_eq!(iv(Some("2000000"), Some("garbage")), None);
        assert_eq!(iv(Some("0"), None), None);
        assert_eq!(iv(Some("-5"), None), None);
        assert_eq!(iv(Some("2s"), None), None);
        assert_eq!(iv(None, Some("4242")), None);
        let n = Notifier::from_vars(None, Some("3000000"), None, own);
        assert_eq!(n.watchdog_ping_period(), Some(Duration::from_millis(1500)));
    }
}
