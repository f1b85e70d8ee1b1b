//! Remote operation over MQTT: command decoding (sans-IO, `command`), the published payloads
//! and the bounded route (`telemetry`), and the async broker link (`mqtt`) the daemon spawns
//! with its ends of the channels (`RemoteLink`).

pub mod command;
pub mod mqtt;
pub mod telemetry;

pub use command::{decode, DecodeContext, Rejection};
pub use mqtt::{run, Clock, MqttSettings, RemoteError, RemoteInput, RemoteLink};
pub use telemetry::{LinkState, RouteMessage, RouteRecorder, Status, Telemetry, TelemetryMessage};
