//! GPS receivers: the serial port, a recorded NMEA log and the simulator as sources of NMEA
//! lines ([`source`]); the sentences themselves are decoded by [`crate::nmea`], which the
//! fix tracker in `control` shares.

pub mod source;
