//! The camera thread: pulls frames from the configured [`FrameSource`], stamps them with the
//! daemon clock and publishes the newest on a `watch` channel. A `watch` holds one value: a
//! perception stage slower than the camera skips frames instead of queueing them, so the
//! robot always acts on the latest view. Bad frames are counted and logged, never fatal; a
//! failed source ends the thread and the stale-frame failsafe stops the robot.

use crate::io::camera::{CameraError, FrameSource, RawFrame};
use crate::io::clock::Clock;
use crate::io::counter;
use crate::vision::RgbImage;
use std::sync::atomic::AtomicU64;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

/// A frame as the pipeline passes it on.
#[derive(Debug)]
pub struct CameraFrame {
    /// From 0, counting only frames delivered.
    pub seq: u64,
    pub captured_ms: u64,
    pub captured_at: Instant,
    pub image: RgbImage,
    /// The device's bytes, when the source has them (see `CapturedFrame::raw`).
    pub raw: Option<RawFrame>,
}

/// What the camera thread counts.
#[derive(Debug, Default)]
pub struct CameraCounters {
    pub captured: AtomicU64,
    /// Frames the source delivered unusable (corrupt, truncated, wrong size).
    pub bad: AtomicU64,
    /// Frames the recorder's tap was too slow to take.
    pub tap_dropped: AtomicU64,
}

/// The latest frame (none before the first).
pub type LatestFrame = Option<Arc<CameraFrame>>;

/// Runs the camera loop until cancelled or the source ends; returns why it ended.
pub fn run(
    mut source: Box<dyn FrameSource>,
    clock: Clock,
    tx: watch::Sender<LatestFrame>,
    tap: Option<std::sync::mpsc::SyncSender<Arc<CameraFrame>>>,
    counters: Arc<CameraCounters>,
    cancel: CancellationToken,
) -> Result<(), CameraError> {
    let name = source.describe();
    tracing::info!(source = %name, "camera started");
    let period = source
        .pace_fps()
        .filter(|f| f.is_finite() && *f > 0.0)
        // Checked: a rate so low its period overflows is no pacing rather than a panic.
        .and_then(|f| Duration::try_from_secs_f64(1.0 / f).ok());
    let mut next = Instant::now();
    let mut seq = 0u64;
    let mut bad_in_a_row = 0u64;
    while !cancel.is_cancelled() {
        if let Some(p) = period {
            let now = Instant::now();
            if next > now {
                std::thread::sleep(next - now);
            } else if now - next > p {
                // Fell behind (a slow decode): restart the schedule instead of bursting.
                next = now;
            }
            next += p;
        }
        match source.next_frame() {
            Ok(Some(frame)) => {
                bad_in_a_row = 0;
                let captured_at = Instant::now();
                let f = CameraFrame {
                    seq,
                    captured_ms: clock.at(captured_at),
                    captured_at,
                    image: frame.image,
                    raw: frame.raw,
                };
                seq += 1;
                counter::bump(&counters.captured);
                let f = Arc::new(f);
                if let Some(tap) = &tap {
                    if tap.try_send(f.clone()).is_err() {
                        counter::bump(&counters.tap_dropped);
                    }
                }
                tx.send_replace(Some(f));
            }
            Ok(None) => {
                tracing::warn!(source = %name, frames = seq, "camera: end of the recording; no more frames");
                return Ok(());
            }
            Err(e @ CameraError::BadFrame { .. }) => {
                counter::bump(&counters.bad);
                bad_in_a_row += 1;
                // Log the first of a run of bad frames and then every 100th, not each one.
                if bad_in_a_row == 1 || bad_in_a_row.is_multiple_of(100) {
                    tracing::warn!(error = %e, in_a_row = bad_in_a_row, "camera: bad frame skipped");
                }
            }
            Err(e) => {
                tracing::error!(error = %e, "camera failed; the robot stops (stale frames)");
                return Err(e);
            }
        }
    }
    Ok(())
}
