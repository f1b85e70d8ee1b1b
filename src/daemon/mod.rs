//! The on-robot daemon (`odbot run`); for now only its systemd notification glue.

pub mod systemd;
