//! Perception: from a camera frame to the obstacle presence in [0, 1] (thesis chapters 6 to
//! 8). Pure computation: frames in, features and presence out; no clock and no I/O besides
//! reading and writing the model file (threads only to split work whose result they do not
//! change).
//!
//! - [`ahead`]: a stream's frames described on worker threads ahead of the stage (batch
//!   commands).
//! - [`condition`]: what the robust feature sets do to a frame before describing it (half
//!   resolution, gain normalisation).
//! - [`features`]: the Table 5 feature vector of a frame against the reference frame.
//! - [`mlp`]: the presence network at inference time (forward pass, input scaling, ablation
//!   mask); the perception stage calls it on every frame.
//! - [`model`]: the JSON model file (format, checks, provenance) that `odbot train` writes and
//!   the daemon, `presence` and replay load.
//! - [`sides`]: presence of the left and right halves of the view, on demand.
//! - [`train`]: training of the candidate networks and the thesis' selection rule, called by
//!   `odbot train`.

pub mod ahead;
pub mod condition;
pub mod dataset;
pub mod features;
pub mod mlp;
pub mod model;
pub mod pipeline;
pub mod sides;
pub mod train;
