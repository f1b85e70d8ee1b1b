//! The decision trace: one JSON object per control tick (interfaces.md, fixtures'
//! `expected/trace.jsonl`), written by `odbot run` with `log.decision_log`, by `record` and
//! by `replay`. Floats are rounded to fixed decimals so that a trace is stable text.

use serde::{Deserialize, Serialize};

/// One control tick's decision.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TraceRecord {
    pub t_ms: u64,
    /// Sequence number of the frame behind the presence, if any yet.
    pub frame: Option<u64>,
    pub presence: Option<f64>,
    pub mode: String,
    pub avoiding: bool,
    pub speed_mps: f64,
    pub steer_deg: f64,
    pub lat: Option<f64>,
    pub lon: Option<f64>,
    pub heading_deg: Option<f64>,
    pub waypoint_index: Option<usize>,
    /// Why the robot is held still although its mode would drive (extra field).
    pub stop_reason: Option<String>,
}

/// Rounds to `decimals` places (for stable text; NaN and infinities never reach a trace).
pub fn round(x: f64, decimals: i32) -> f64 {
    let k = 10f64.powi(decimals);
    let r = (x * k).round() / k;
    if r == 0.0 {
        0.0 // no "-0.0" in the text
    } else {
        r
    }
}

impl TraceRecord {
    /// One JSONL line (without the newline).
    pub fn to_line(&self) -> String {
        serde_json::to_string(self).unwrap_or_else(|e| format!("{{\"error\":\"{e}\"}}"))
    }
}
