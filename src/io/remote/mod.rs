//! Remote operation over MQTT: command decoding (sans-IO, `command`), the published payloads
//! and the bounded route (`telemetry`), the link's state machine (sans-IO, `link_state`), and
//! the async broker link (`mqtt`) the daemon spawns with its ends of the channels
//! (`RemoteLink`), a thin shell that performs what `link_state` decides; the camera topic's
//! thumbnails and their header (`camera`).

pub mod camera;
pub mod command;
pub mod link_state;
pub mod mqtt;
pub mod telemetry;

pub use command::{decode, DecodeContext, Rejection};
pub use mqtt::{run, Clock, MqttSettings, RemoteError, RemoteInput, RemoteLink};
pub use telemetry::{LinkState, RouteMessage, RouteRecorder, Status, Telemetry, TelemetryMessage};
