//! The thumbnail thread: downscales and JPEG-encodes the frames perception hands it for the
//! camera topic (`odbot/<id>/camera`, see `io::remote::camera`), off the control loop and off
//! the perception thread, and puts the newest thumbnail on a `watch` the MQTT link publishes
//! from. Perception offers at most one frame per `camera_hz` period through a one-slot
//! channel and never waits: a frame offered while the encoder is still busy is dropped and
//! counted (`ThumbnailCounters::dropped_busy`), so a slow encoder costs thumbnails, never
//! perception time.

use crate::io::camera::capture::CameraFrame;
use crate::io::counter;
use crate::io::remote::camera::{encode_jpeg, Thumbnail, ThumbnailCounters};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

/// The newest thumbnail (none before the first). A `watch`: the link publishes the latest
/// and a thumbnail it has not got to yet is replaced, never queued.
pub type LatestThumbnail = Option<Arc<Thumbnail>>;

/// What the thumbnails look like and how often they are taken (`mqtt.camera_*`).
#[derive(Clone, Copy, Debug)]
pub struct ThumbnailSettings {
    pub width_px: u32,
    pub height_px: u32,
    pub quality: u8,
    pub period: Duration,
}

/// Perception's end: offers a frame when a period has passed since the last one offered.
pub struct ThumbnailTap {
    tx: SyncSender<(Arc<CameraFrame>, f32)>,
    period: Duration,
    last: Option<Instant>,
    counters: Arc<ThumbnailCounters>,
}

impl ThumbnailTap {
    /// Offers `frame` with its presence if a thumbnail is due; never blocks.
    pub fn offer(&mut self, frame: &Arc<CameraFrame>, presence: f64) {
        let now = Instant::now();
        if self
            .last
            .is_some_and(|t| now.duration_since(t) < self.period)
        {
            return;
        }
        self.last = Some(now);
        match self.tx.try_send((frame.clone(), presence as f32)) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                counter::bump(&self.counters.dropped_busy);
            }
            // The thumbnail thread has ended (cancelled): nothing to do.
            Err(TrySendError::Disconnected(_)) => {}
        }
    }
}

/// The tap for perception and the receiving end for [`run`]. The channel holds one frame:
/// when it is full the encoder is busy and the offer is dropped.
pub fn channel(
    settings: ThumbnailSettings,
    counters: Arc<ThumbnailCounters>,
) -> (ThumbnailTap, Receiver<(Arc<CameraFrame>, f32)>) {
    let (tx, rx) = std::sync::mpsc::sync_channel(1);
    (
        ThumbnailTap {
            tx,
            period: settings.period,
            last: None,
            counters,
        },
        rx,
    )
}

/// Encodes until cancelled or perception is gone. An encoding error is logged (once per
/// kind, then counted as a busy drop) and the frame skipped.
pub fn run(
    settings: ThumbnailSettings,
    frames: Receiver<(Arc<CameraFrame>, f32)>,
    out: watch::Sender<LatestThumbnail>,
    counters: Arc<ThumbnailCounters>,
    cancel: CancellationToken,
) {
    let mut warned = false;
    while !cancel.is_cancelled() {
        // Woken now and then to notice the cancel: the sender only goes away with perception.
        let (frame, presence) = match frames.recv_timeout(Duration::from_millis(200)) {
            Ok(f) => f,
            Err(RecvTimeoutError::Timeout) => continue,
            Err(RecvTimeoutError::Disconnected) => return,
        };
        let started = Instant::now();
        match encode_jpeg(
            &frame.image,
            settings.width_px,
            settings.height_px,
            settings.quality,
        ) {
            Ok((jpeg, width, height)) => {
                counters.record_encode(started.elapsed().as_micros() as u64);
                let thumb = Thumbnail {
                    frame: frame.seq,
                    captured_ms: frame.captured_ms,
                    presence: presence.is_finite().then_some(presence),
                    width,
                    height,
                    jpeg,
                };
                out.send_replace(Some(Arc::new(thumb)));
            }
            Err(e) => {
                counter::bump(&counters.dropped_busy);
                if !warned {
                    tracing::warn!(frame = frame.seq, error = %e, "thumbnail not encoded");
                    warned = true;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::RgbImage;

    fn frame(seq: u64) -> Arc<CameraFrame> {
        Arc::new(CameraFrame {
            seq,
            captured_ms: 1000 + seq,
            captured_at: Instant::now(),
            image: RgbImage::from_fn(320, 240, |x, y| [x as u8, y as u8, 7]),
            raw: None,
        })
    }

    #[test]
    fn frames_offered_faster_than_the_rate_or_while_busy_are_dropped_not_queued() {
        let counters = Arc::new(ThumbnailCounters::default());
        let settings = ThumbnailSettings {
            width_px: 160,
            height_px: 120,
            quality: 60,
            period: Duration::ZERO,
        };
        let (mut tap, rx) = channel(settings, counters.clone());
        // Nobody encodes: the first fills the slot, the next two are dropped as busy.
        for seq in 0..3 {
            tap.offer(&frame(seq), 0.2);
        }
        assert_eq!(counter::get(&counters.dropped_busy), 2);
        let (tx, mut latest) = watch::channel(None);
        let cancel = CancellationToken::new();
        let (c2, k2) = (counters.clone(), cancel.clone());
        let worker = std::thread::spawn(move || run(settings, rx, tx, c2, k2));
        let deadline = Instant::now() + Duration::from_secs(10);
        while latest.borrow_and_update().is_none() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(5));
        }
        let thumb = latest.borrow().clone().expect("a thumbnail");
        assert_eq!(
            (thumb.frame, thumb.captured_ms),
            (0, 1000),
            "the first offered"
        );
        assert_eq!((thumb.width, thumb.height), (160, 120));
        assert_eq!(thumb.presence, Some(0.2));
        assert_eq!(counter::get(&counters.encoded), 1);
        cancel.cancel();
        drop(tap);
        worker.join().expect("thread ends");

        // The rate limit: a second offer within the period is not even tried.
        let (mut tap, _rx) = channel(
            ThumbnailSettings {
                period: Duration::from_secs(60),
                ..settings
            },
            counters.clone(),
        );
        tap.offer(&frame(5), 0.1);
        tap.offer(&frame(6), 0.1);
        assert_eq!(counter::get(&counters.dropped_busy), 2, "unchanged");
    }
}
