//! Sources and sinks: thin shells around sans-IO codecs, one module per device family.

pub mod camera;
pub mod gps;
pub mod motor;
pub mod remote;
