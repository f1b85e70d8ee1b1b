//! The `odbot` sub-commands: each module owns one command's argument handling and output, and
//! calls the library for the work. `main.rs` only parses and dispatches.

pub mod descriptors;
pub mod gps;
