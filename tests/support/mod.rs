//! Broker and operator code shared by the MQTT test files (`tests/mqtt.rs`,
//! `tests/mqtt_daemon.rs`, `tests/test_broker.rs`): the test broker of `broker.rs` in this
//! process on an ephemeral loopback port (or the broker `ODBOT_TEST_MQTT_PORT` names), a
//! mosquitto child process that a test may kill and restart, and the operator, a plain rumqttc
//! client that records what it receives.

// Each test file uses a different part of this module; what one file leaves unused is not dead.
#![allow(dead_code)]

pub mod broker;
pub mod webdriver;

use rumqttc::{AsyncClient, MqttOptions, Packet, QoS};
use serde_json::Value;
use std::time::Duration;
use tokio::sync::mpsc;
use tokio::time::{timeout, Instant};

/// A free loopback port, for mosquitto, which is told its port on the command line (and
/// restarts on the same one): the port is taken from the OS and released just before
/// mosquitto binds it.
pub fn free_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").expect("bind an ephemeral port");
    l.local_addr().expect("local addr").port()
}

/// Starts the test broker (`broker.rs`) on 127.0.0.1, on a port the OS picks, and returns
/// that port; it is listening when this returns and runs until the test process exits. With
/// `ODBOT_TEST_MQTT_PORT` set, uses the broker already listening on that loopback port instead
/// (anonymous access), so the same scenarios run against mosquitto.
pub async fn start_broker() -> u16 {
    if let Some(port) = std::env::var("ODBOT_TEST_MQTT_PORT")
        .ok()
        .and_then(|p| p.parse().ok())
    {
        return port;
    }
    broker::Broker::start()
        .expect("start the test broker")
        .detach()
}

/// What the operator's client receives.
#[derive(Debug)]
pub enum OpMsg {
    Publish {
        topic: String,
        payload: Vec<u8>,
        retain: bool,
    },
    SubAck,
}

pub struct Operator {
    pub client: AsyncClient,
    pub rx: mpsc::UnboundedReceiver<OpMsg>,
}

impl Operator {
    pub async fn connect(port: u16, name: &str) -> Operator {
        let mut o = MqttOptions::new(name, "127.0.0.1", port);
        o.set_keep_alive(Duration::from_secs(5));
        o.set_max_packet_size(1 << 20, 1 << 20);
        o.set_inflight(100);
        let (client, mut eventloop) = AsyncClient::new(o, 1024);
        let (tx, rx) = mpsc::unbounded_channel();
        let (up_tx, up_rx) = tokio::sync::oneshot::channel();
        tokio::spawn(async move {
            let mut up = Some(up_tx);
            loop {
                match eventloop.poll().await {
                    Ok(rumqttc::Event::Incoming(Packet::ConnAck(_))) => {
                        if let Some(u) = up.take() {
                            let _ = u.send(());
                        }
                    }
                    Ok(rumqttc::Event::Incoming(Packet::Publish(p))) => {
                        let msg = OpMsg::Publish {
                            topic: p.topic,
                            payload: p.payload.to_vec(),
                            retain: p.retain,
                        };
                        if tx.send(msg).is_err() {
                            return;
                        }
                    }
                    Ok(rumqttc::Event::Incoming(Packet::SubAck(_))) => {
                        let _ = tx.send(OpMsg::SubAck);
                    }
                    Ok(_) => {}
                    Err(_) => tokio::time::sleep(Duration::from_millis(50)).await,
                }
            }
        });
        timeout(Duration::from_secs(5), up_rx)
            .await
            .expect("operator connects")
            .expect("operator task alive");
        Operator { client, rx }
    }

    pub async fn subscribe(&mut self, filter: &str) {
        self.client
            .subscribe(filter, QoS::AtLeastOnce)
            .await
            .expect("subscribe queued");
        let deadline = Instant::now() + Duration::from_secs(5);
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match timeout(left, self.rx.recv()).await {
                Ok(Some(OpMsg::SubAck)) => return,
                Ok(Some(_)) => {}
                _ => panic!("no SUBACK for {filter}"),
            }
        }
    }

    pub async fn publish(&self, topic: &str, payload: impl Into<Vec<u8>>) {
        self.client
            .publish(topic, QoS::AtLeastOnce, false, payload.into())
            .await
            .expect("publish queued");
    }

    /// The next message on a topic ending with `suffix` (others are skipped).
    pub async fn next_on(&mut self, suffix: &str, within: Duration) -> Option<(Vec<u8>, bool)> {
        let deadline = Instant::now() + within;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match timeout(left, self.rx.recv()).await {
                Ok(Some(OpMsg::Publish {
                    topic,
                    payload,
                    retain,
                })) if topic.ends_with(suffix) => return Some((payload, retain)),
                Ok(Some(_)) => {}
                _ => return None,
            }
        }
    }

    pub async fn next_json(&mut self, suffix: &str, within: Duration) -> Option<Value> {
        let (p, _) = self.next_on(suffix, within).await?;
        serde_json::from_slice(&p).ok()
    }

    /// Waits for a status message with the given state; returns whether it was retained.
    pub async fn wait_status(&mut self, state: &str, within: Duration) -> Option<bool> {
        let deadline = Instant::now() + within;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let (p, retain) = self.next_on("/status", left).await?;
            let v: Value = serde_json::from_slice(&p).ok()?;
            if v["state"] == state {
                return Some(retain);
            }
        }
    }
}

/// A mosquitto broker in a child process (`mosquitto -p PORT`, loopback, anonymous), which a
/// test can kill without a goodbye and restart on the same port, as a crashed broker would.
/// Killed when dropped.
pub struct Mosquitto {
    pub port: u16,
    /// A Unix-socket listener as well as the TCP port (`start_with_socket`).
    pub socket: Option<std::path::PathBuf>,
    child: Option<std::process::Child>,
}

impl Mosquitto {
    /// Whether the `mosquitto` binary can be run (it lives in /usr/sbin on Debian).
    pub fn binary() -> Option<std::path::PathBuf> {
        let path = std::env::var_os("PATH").unwrap_or_default();
        std::env::split_paths(&path)
            .chain([std::path::PathBuf::from("/usr/sbin")])
            .map(|d| d.join("mosquitto"))
            .find(|p| p.is_file())
    }

    /// Starts it on a free port; `None` when the binary is missing.
    pub async fn start() -> Option<Mosquitto> {
        let mut m = Mosquitto {
            port: free_port(),
            socket: None,
            child: None,
        };
        m.restart().await?;
        Some(m)
    }

    /// Starts it with a Unix-socket listener at `socket` as well as a loopback TCP port (for
    /// the operator); `None` when the binary is missing.
    pub async fn start_with_socket(socket: &std::path::Path) -> Option<Mosquitto> {
        let _ = std::fs::remove_file(socket);
        let mut m = Mosquitto {
            port: free_port(),
            socket: Some(socket.to_path_buf()),
            child: None,
        };
        m.restart().await?;
        Some(m)
    }

    /// (Re)starts it on its port and waits until it accepts connections.
    pub async fn restart(&mut self) -> Option<()> {
        let bin = Self::binary()?;
        let mut cmd = std::process::Command::new(bin);
        match &self.socket {
            None => {
                cmd.args(["-p", &self.port.to_string()]);
            }
            Some(socket) => {
                // Listeners on the command line are TCP only: a config file. `user root`: run
                // as root (CI), mosquitto would otherwise switch to its own user, which cannot
                // create the socket in the test's directory.
                let conf = socket.with_extension("conf");
                let text = format!(
                    "user root\nallow_anonymous true\nlistener {} 127.0.0.1\nlistener 0 {}\n",
                    self.port,
                    socket.display()
                );
                std::fs::write(&conf, text).ok()?;
                cmd.arg("-c").arg(conf);
            }
        }
        let child = cmd
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .ok()?;
        self.child = Some(child);
        let deadline = Instant::now() + Duration::from_secs(10);
        while tokio::net::TcpStream::connect(("127.0.0.1", self.port))
            .await
            .is_err()
        {
            assert!(Instant::now() < deadline, "mosquitto did not start");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        Some(())
    }

    /// SIGKILL: the broker vanishes, its clients see their connections reset.
    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

impl Drop for Mosquitto {
    fn drop(&mut self) {
        self.kill();
    }
}

/// The fields every `telemetry` message carries (interfaces.md, the MQTT table).
pub const TELEMETRY_FIELDS: [&str; 17] = odbot::io::remote::telemetry::FIELDS;
