//! GPS receivers: NMEA 0183 framing and decoding (sans-IO); the serial, log-file and
//! simulator backends plug in beside it.

pub mod nmea;
