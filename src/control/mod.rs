//! Control: pure state machines stepped by the caller with (time, latest presence, latest
//! position, remote commands), returning motor commands and events. Waypoint navigation in a
//! local ENU frame, the thesis' right-turn avoidance, operating modes and failsafes. No
//! threads, no clock, no I/O: the daemon, the simulator and replay all drive the same code.
//! Beside the controller: the pre-arm checks ([`arming`]) and the decision-trace record
//! ([`trace`]) the daemon's control core decides and writes with.

pub mod arming;
pub mod avoid;
pub mod controller;
pub mod core;
pub mod geo;
pub mod mode;
pub mod navigate;
pub mod position;
pub mod trace;

pub use controller::{
    Command, ControlParams, Controller, Event, EventKind, Located, MotorCommand, Perceived,
    TickInput, TickOutput,
};
pub use geo::{Enu, LatLon, LocalFrame};
pub use mode::Mode;
