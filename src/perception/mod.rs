//! Perception: from the features of a camera frame to obstacle presence (thesis chapters 7
//! and 8). Pure computation, no I/O besides the model file, no clock.
//!
//! - [`mlp`]: the presence network at inference time (forward pass, input scaling, ablation
//!   mask); the perception stage calls it on every frame.
//! - [`model`]: the JSON model file (format, checks, provenance) that `odbot train` writes and
//!   the daemon, `presence` and replay load.
//! - [`train`]: training of the candidate networks and the thesis' selection rule, called by
//!   `odbot train`.

pub mod mlp;
pub mod model;
pub mod train;
