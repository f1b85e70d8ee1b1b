//! odbot: the on-robot controller of the OdBot 2 rover, after Senlet (2006), "Vision Based
//! Obstacle Detection and Avoidance Using Low Level Image Features".
//!
//! The crate is laid out along the data flow (see `docs/` and the README):
//! - [`vision`]: pure image maths, the MPEG-7 descriptors (DCD, SCD, EHD, HTD) and their
//!   matching functions, value for value as the XM reference software computes them.
//! - [`video`]: video input (Y4M, MJPEG, frame directories) decoded to RGB frames, and the
//!   writers of synthetic videos.
//! - [`perception`]: the Table 5 feature vector, the presence network (MLP), its model file
//!   and its training.
//! - [`recipe`]: the training recipes of the built-in models (data, feature set, stream rules).
//! - [`eval`]: scores of a presence model against truth (ROC AUC, F1, MSE, trigger
//!   analysis) over labelled sequences, for `odbot presence` and `odbot evaluate`.
//! - [`control`]: navigation, avoidance, modes and failsafes (pure state machines).
//! - [`sim`]: the OdBot 2 simulator (vehicle, scene renderer, GPS, scenarios, closed loop).
//! - [`io`]: sans-IO codecs and device shells (NMEA GPS, motor line protocol).
//! - [`par`]: index-ordered work on a few threads (recipes, evaluation).
//! - [`plot`]: SVG/PNG figures for the tools.
//! - [`daemon`]: the on-robot daemon (`odbot run`) and its systemd integration.
//! - [`cli`]: the `odbot` sub-commands that are thin wrappers around the library.

pub mod cli;
pub mod config;
pub mod control;
pub mod daemon;
pub mod eval;
pub mod io;
pub mod nmea;
pub mod par;
pub mod perception;
pub mod plot;
pub mod recipe;
pub mod report;
pub mod rng;
pub mod sim;
#[cfg(feature = "station")]
pub mod station;
pub mod synth;
pub mod video;
pub mod vision;
