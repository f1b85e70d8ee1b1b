//! Decoding a video ahead of its consumer on a thread of its own, so decoding one frame
//! overlaps with describing the previous one (`odbot presence`: the decode of a PNG or Y4M
//! frame is a fifth to a half of what the robust model's perception costs).

use super::{Frame, VideoError, VideoSource};
use std::sync::mpsc::{sync_channel, Receiver};
use std::thread::JoinHandle;

/// Frames of a [`VideoSource`], decoded up to `depth` frames ahead on a decoding thread (the
/// same items in the same order as the source's own iterator). When the thread cannot be
/// started the source is read on the caller's thread instead.
pub enum DecodeAhead {
    Thread {
        frames: Option<Receiver<Result<Frame, VideoError>>>,
        decoder: Option<JoinHandle<()>>,
    },
    /// Boxed: a source is far larger than the channel's ends.
    Inline(Box<VideoSource>),
}

impl DecodeAhead {
    pub fn new(source: VideoSource, depth: usize) -> Self {
        let (tx, rx) = sync_channel(depth.max(1));
        // The source moves into the thread only if it starts; keep it reachable otherwise.
        let cell = std::sync::Arc::new(std::sync::Mutex::new(Some(source)));
        let shared = cell.clone();
        let spawned = std::thread::Builder::new()
            .name("odbot-decode".into())
            .spawn(move || {
                let Some(source) = shared.lock().ok().and_then(|mut s| s.take()) else {
                    return;
                };
                for item in source {
                    // The consumer is gone (it stopped at an error, or was dropped).
                    if tx.send(item).is_err() {
                        return;
                    }
                }
            });
        match spawned {
            Ok(handle) => Self::Thread {
                frames: Some(rx),
                decoder: Some(handle),
            },
            Err(e) => {
                tracing::warn!(error = %e, "no decoding thread; decoding in line");
                match cell.lock().ok().and_then(|mut s| s.take()) {
                    Some(source) => Self::Inline(Box::new(source)),
                    // Unreachable in practice: the thread never ran, so the source is there.
                    None => Self::Thread {
                        frames: None,
                        decoder: None,
                    },
                }
            }
        }
    }
}

impl Iterator for DecodeAhead {
    type Item = Result<Frame, VideoError>;

    fn next(&mut self) -> Option<Self::Item> {
        match self {
            Self::Thread { frames, .. } => frames.as_ref()?.recv().ok(),
            Self::Inline(source) => source.next(),
        }
    }
}

impl Drop for DecodeAhead {
    fn drop(&mut self) {
        if let Self::Thread { frames, decoder } = self {
            // Closing the channel first lets a decoder blocked on a full queue end.
            drop(frames.take());
            if let Some(handle) = decoder.take() {
                let _ = handle.join();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::video::y4m::{WriteChroma, Y4mWriter};
    use crate::video::FrameRate;
    use crate::vision::RgbImage;

    fn video(frames: usize, corrupt_tail: bool) -> Vec<u8> {
        let mut out = Vec::new();
        let rate = FrameRate::new(30, 1).expect("rate");
        let mut w =
            Y4mWriter::new(&mut out, "t.y4m", 32, 32, WriteChroma::C444, rate).expect("writer");
        for i in 0..frames {
            let img = RgbImage::from_fn(32, 32, |x, y| [i as u8, x as u8, y as u8]);
            w.write_frame(&img).expect("frame");
        }
        w.finish().expect("finish");
        if corrupt_tail {
            out.extend_from_slice(b"FRAME\n\x01\x02");
        }
        out
    }

    fn source(bytes: Vec<u8>) -> VideoSource {
        VideoSource::y4m(std::io::Cursor::new(bytes), "t.y4m").expect("y4m")
    }

    #[test]
    fn frames_and_errors_come_in_the_sources_order() {
        let bytes = video(7, true);
        let seen = |r: Result<Frame, VideoError>| {
            r.map(|f| (f.index, f.image.view().row(0).to_vec()))
                .map_err(|e| e.to_string())
        };
        let direct: Vec<_> = source(bytes.clone()).map(seen).collect();
        let ahead: Vec<_> = DecodeAhead::new(source(bytes), 2).map(seen).collect();
        assert!(direct[6].is_ok() && direct[7].is_err(), "{:?}", direct[7]);
        assert_eq!(direct.len(), 8, "seven frames and the truncated one");
        assert_eq!(ahead, direct);
    }

    #[test]
    fn a_consumer_that_stops_early_does_not_hang_the_decoder() {
        let mut frames = DecodeAhead::new(source(video(50, false)), 1);
        assert!(frames.next().is_some_and(|f| f.is_ok()));
        drop(frames); // joins the decoding thread, which is blocked on the full queue
    }
}
