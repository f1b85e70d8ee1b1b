//! odbot: the on-robot controller of the OdBot 2 rover, after Senlet (2006), "Vision Based
//! Obstacle Detection and Avoidance Using Low Level Image Features".
//!
//! The crate is laid out along the data flow (see `docs/` and the README):
//! - [`vision`]: pure image maths, the MPEG-7 descriptors (DCD, SCD, EHD, HTD) and their
//!   matching functions, value for value as the XM reference software computes them.
//! - [`perception`]: the presence network (MLP), its model file and its training.
//! - [`cli`]: the `odbot` sub-commands that are thin wrappers around the library.

pub mod cli;
pub mod perception;
pub mod rng;
pub mod sim;
pub mod vision;
