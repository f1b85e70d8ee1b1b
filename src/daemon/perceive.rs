//! The perception thread: waits for a new frame on the camera's `watch`, runs the pure
//! [`Perception`] stage on it (descriptors, features, MLP: milliseconds of CPU, so never on
//! the async reactor) and sends the result, tagged with the frame's sequence number and
//! capture time, to the control loop. The result channel is bounded; when it is full the
//! control loop is stalled, the result is dropped and counted (the watchdog deals with a
//! stalled loop). With the camera topic on, it also offers the frame and its presence to the
//! thumbnail thread (`thumbnails`), at most once per period and never waiting.

use super::stats::Stats;
use super::thumbnails::ThumbnailTap;
use crate::control::avoid::PresenceReading;
use crate::control::Perceived;
use crate::io::camera::capture::LatestFrame;
use crate::io::counter;
use crate::perception::features::FeatureError;
use crate::perception::pipeline::{Described, Perception};
use crate::vision::RgbImage;
use std::sync::Arc;
use std::time::Instant;
use tokio::runtime::Handle;
use tokio::sync::{mpsc, watch};
use tokio_util::sync::CancellationToken;

/// The presence reading of one frame: the centre, and the sides when the stage has them
/// enabled (a failed side reading is logged and left out; the centre still counts).
pub fn reading(
    perception: &mut Perception,
    image: &RgbImage,
    seq: u64,
) -> Result<PresenceReading, FeatureError> {
    let r = perception.process(image)?;
    Ok(with_sides(perception, image, r.presence, seq))
}

/// [`reading`] of a frame described ahead (replay): the same reading, so a fixture is
/// perceived exactly as the live thread perceives.
pub fn reading_described(
    perception: &mut Perception,
    described: Described,
    image: &RgbImage,
    seq: u64,
) -> Result<PresenceReading, FeatureError> {
    let r = perception.process_described(described)?;
    Ok(with_sides(perception, image, r.presence, seq))
}

fn with_sides(
    perception: &mut Perception,
    image: &RgbImage,
    centre: f64,
    seq: u64,
) -> PresenceReading {
    let (left, right) = match perception.process_sides(image) {
        Some(Ok(s)) => (Some(s.left), Some(s.right)),
        Some(Err(e)) => {
            tracing::warn!(frame = seq, error = %e, "side presence failed");
            (None, None)
        }
        None => (None, None),
    };
    PresenceReading {
        centre,
        left,
        right,
    }
}

/// Runs until cancelled or the camera is gone.
#[allow(clippy::too_many_arguments)]
pub fn run(
    mut perception: Perception,
    sides: bool,
    mut frames: watch::Receiver<LatestFrame>,
    results: mpsc::Sender<(Perceived, Instant)>,
    mut thumbnails: Option<ThumbnailTap>,
    stats: Arc<Stats>,
    handle: Handle,
    cancel: CancellationToken,
) {
    if sides {
        // The avoidance policy reads the left and right halves: two more regions a frame.
        perception.enable_sides();
    }
    loop {
        let changed = handle.block_on(async {
            tokio::select! {
                _ = cancel.cancelled() => false,
                r = frames.changed() => r.is_ok(),
            }
        });
        if !changed {
            return;
        }
        let Some(frame) = frames.borrow_and_update().clone() else {
            continue;
        };
        match reading(&mut perception, &frame.image, frame.seq) {
            Ok(presence) => {
                counter::bump(&stats.frames_processed);
                let latency_ms = frame.captured_at.elapsed().as_secs_f64() * 1e3;
                let p = Perceived {
                    presence,
                    frame: frame.seq,
                    captured_ms: frame.captured_ms,
                    latency_ms,
                };
                tracing::debug!(
                    frame = frame.seq,
                    presence = p.presence.centre,
                    latency_ms,
                    "perceived"
                );
                let centre = p.presence.centre;
                if results.try_send((p, frame.captured_at)).is_err() {
                    counter::bump(&stats.results_dropped);
                }
                // After the result is on its way: the offer is a clone of an `Arc` and a
                // `try_send`, the encoding happens on the thumbnail thread.
                if let Some(tap) = thumbnails.as_mut() {
                    tap.offer(&frame, centre);
                }
            }
            Err(e) => {
                counter::bump(&stats.perception_errors);
                tracing::warn!(frame = frame.seq, error = %e, "perception failed on a frame");
            }
        }
    }
}
