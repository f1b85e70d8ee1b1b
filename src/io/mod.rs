//! Sources and sinks: thin shells around sans-IO codecs, one module per device family.

pub mod camera;
pub mod clock;
pub mod counter;
pub mod gps;
pub mod motor;
pub mod remote;
pub mod sim;
