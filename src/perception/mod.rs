//! Perception: from a camera frame to the obstacle presence in [0, 1]. Pure: frames in,
//! features and presence out; no I/O, no clock, no threads.

pub mod features;
