//! Describing a stream's frames on worker threads, ahead of the [`Perception`] stage that
//! reads them, for the batch commands (`odbot presence`, replay). A frame's descriptors depend
//! on the frame alone, so frame `i` goes to worker `i mod n` and the results come back in
//! frame order: the presences are the same bit for bit as one thread's (tested below).
//!
//! This is throughput, not latency: each frame still takes one core for as long as it did, but
//! two cores describe two frames at once. The daemon does not use it; it perceives the newest
//! frame as soon as it arrives and splits that one frame's regions instead
//! (`perception.threads`).

use super::pipeline::{Described, Describer, Perception};
use crate::vision::RgbImage;
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::thread::JoinHandle;

/// Most describing threads: beyond the cores the machine has, more only costs memory (each
/// holds its own extractors and their tables).
pub const MAX_WORKERS: usize = 4;

/// Frames queued per worker: one being described, one waiting.
const DEPTH: usize = 2;

/// The available cores, at most [`MAX_WORKERS`].
pub fn default_workers() -> usize {
    std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(MAX_WORKERS)
}

/// The frames of `source` (`Ok` items carry a frame, `Err` items pass through in place),
/// each `Ok` with its [`Described`], in the source's order. `image` says where an item's
/// picture is. With one worker, or when no thread can be started, frames are described on
/// the caller's thread as they are taken.
pub struct DescribeAhead<I, F, E> {
    source: I,
    image: fn(&F) -> &RgbImage,
    /// Empty when describing in line.
    workers: Vec<Worker<F, E>>,
    inline: Option<Describer>,
    /// Items sent to the workers and items returned: item `k` goes to and comes back from
    /// worker `k mod n`.
    sent: usize,
    taken: usize,
    exhausted: bool,
}

struct Worker<F, E> {
    to: Option<SyncSender<Result<F, E>>>,
    from: Receiver<Result<(F, Described), E>>,
    thread: Option<JoinHandle<()>>,
}

impl<I, F, E> DescribeAhead<I, F, E>
where
    I: Iterator<Item = Result<F, E>>,
    F: Send + 'static,
    E: Send + 'static,
{
    /// Describes with up to `workers` threads (at least 1), each with a [`Describer`] of
    /// `perception` (so enable its sides before).
    pub fn new(
        source: I,
        image: fn(&F) -> &RgbImage,
        perception: &Perception,
        workers: usize,
    ) -> Self {
        let mut started = Vec::new();
        if workers > 1 {
            for i in 0..workers {
                match Worker::start(i, perception.describer(), image) {
                    Ok(w) => started.push(w),
                    Err(e) => {
                        tracing::warn!(error = %e, started = i, "fewer describing threads");
                        break;
                    }
                }
            }
        }
        let inline = (started.len() < 2).then(|| perception.describer());
        if inline.is_some() {
            // One thread would only add a hand-over to each frame.
            started.clear();
        }
        Self {
            source,
            image,
            workers: started,
            inline,
            sent: 0,
            taken: 0,
            exhausted: false,
        }
    }

    /// How many threads describe (1: the caller's).
    pub fn workers(&self) -> usize {
        self.workers.len().max(1)
    }

    /// Sends source items until every worker has [`DEPTH`] or the source ends.
    fn fill(&mut self) {
        while !self.exhausted && self.sent - self.taken < DEPTH * self.workers.len() {
            let Some(item) = self.source.next() else {
                self.exhausted = true;
                return;
            };
            let w = self.sent % self.workers.len();
            self.sent += 1;
            // A worker that is gone has panicked: reported when its result is awaited.
            if let Some(to) = &self.workers[w].to {
                let _ = to.send(item);
            }
        }
    }
}

impl<F: Send + 'static, E: Send + 'static> Worker<F, E> {
    fn start(
        i: usize,
        mut describer: Describer,
        image: fn(&F) -> &RgbImage,
    ) -> std::io::Result<Self> {
        let (to, inbox) = sync_channel::<Result<F, E>>(DEPTH);
        let (outbox, from) = sync_channel(DEPTH);
        let thread = std::thread::Builder::new()
            .name(format!("odbot-describe-{i}"))
            .spawn(move || {
                for item in inbox {
                    let out = item.map(|f| {
                        let d = describer.describe(image(&f));
                        (f, d)
                    });
                    // The consumer is gone: stop.
                    if outbox.send(out).is_err() {
                        return;
                    }
                }
            })?;
        Ok(Self {
            to: Some(to),
            from,
            thread: Some(thread),
        })
    }
}

impl<I, F, E> Iterator for DescribeAhead<I, F, E>
where
    I: Iterator<Item = Result<F, E>>,
    F: Send + 'static,
    E: Send + 'static,
{
    type Item = Result<(F, Described), E>;

    fn next(&mut self) -> Option<Self::Item> {
        if let Some(describer) = &mut self.inline {
            let image = self.image;
            return self.source.next().map(|item| {
                item.map(|f| {
                    let d = describer.describe(image(&f));
                    (f, d)
                })
            });
        }
        self.fill();
        if self.taken == self.sent {
            return None;
        }
        let w = self.taken % self.workers.len();
        self.taken += 1;
        match self.workers[w].from.recv() {
            Ok(out) => Some(out),
            Err(_) => {
                // The worker's end closed with our item in it: it panicked. Re-raise that
                // panic here, where a one-thread run would have panicked.
                let thread = self.workers[w].thread.take();
                match thread.map(JoinHandle::join) {
                    Some(Err(panic)) => std::panic::resume_unwind(panic),
                    _ => None,
                }
            }
        }
    }
}

impl<I, F, E> Drop for DescribeAhead<I, F, E> {
    fn drop(&mut self) {
        for w in &mut self.workers {
            // Closing its inbox ends a worker once it has finished its frame.
            drop(w.to.take());
        }
        for w in &mut self.workers {
            // Results not taken are dropped, so a worker blocked on a full outbox ends too.
            while w.from.try_recv().is_ok() {}
            if let Some(t) = w.thread.take() {
                let _ = t.join();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::perception::pipeline::{FrameResult, RefreshPolicy};
    use crate::vision::RgbImage;

    /// Frames that change: a blue block sliding in over a textured ground.
    fn frames(n: usize) -> Vec<RgbImage> {
        (0..n)
            .map(|i| {
                RgbImage::from_fn(160, 120, |x, y| {
                    if (x + 8 * i) > 150 && (40..90).contains(&y) {
                        [30, 60, 200]
                    } else {
                        let t = ((x * 7 + y * 13 + i) % 23) as u8;
                        [90 + t, 120 + t / 2, 60 + t]
                    }
                })
            })
            .collect()
    }

    type Out = (FrameResult, Option<(f64, f64)>);

    fn sides(p: &mut Perception, img: &RgbImage) -> Option<(f64, f64)> {
        p.process_sides(img)
            .map(|s| s.map(|s| (s.left, s.right)).expect("side features"))
    }

    fn one_thread(p: &mut Perception, frames: &[RgbImage]) -> Vec<Out> {
        frames
            .iter()
            .map(|f| {
                let r = p.process(f).expect("features");
                (r, sides(p, f))
            })
            .collect()
    }

    fn ahead(p: &mut Perception, frames: &[RgbImage], workers: usize) -> Vec<Out> {
        let source = frames.iter().cloned().map(Ok::<_, ()>);
        let described: Vec<_> = DescribeAhead::new(source, |f| f, p, workers).collect();
        described
            .into_iter()
            .map(|item| {
                let (f, d) = item.expect("no source error");
                let r = p.process_described(d).expect("features");
                (r, sides(p, &f))
            })
            .collect()
    }

    #[test]
    fn frames_described_ahead_give_the_one_thread_presences_bit_for_bit() {
        let model = crate::perception::model::resolve("robust").expect("built-in model");
        let refresh = RefreshPolicy {
            below: 0.3,
            frames: 3,
        };
        let frames = frames(13);
        let stage = || {
            let mut p = Perception::new(&model, None, Some(refresh)).expect("model");
            p.enable_sides();
            p
        };
        let one = one_thread(&mut stage(), &frames);
        assert!(
            one.iter().skip(1).any(|(r, _)| r.new_reference),
            "a later frame became the reference"
        );
        assert!(
            one.iter().all(|(_, s)| s.is_some()),
            "every frame has sides"
        );
        for workers in [1, 2, 3, 5] {
            assert_eq!(
                ahead(&mut stage(), &frames, workers),
                one,
                "{workers} workers"
            );
        }
    }

    #[test]
    fn source_errors_come_back_in_place_and_an_early_stop_does_not_hang() {
        let model = crate::perception::model::resolve("robust").expect("built-in model");
        let p = Perception::new(&model, None, None).expect("model");
        let frames = frames(6);
        let source = frames
            .iter()
            .enumerate()
            .map(|(i, f)| if i == 3 { Err(i) } else { Ok(f.clone()) });
        let got: Vec<_> = DescribeAhead::new(source, |f| f, &p, 2)
            .map(|item| item.map(|_| ()))
            .collect();
        assert_eq!(got, [Ok(()), Ok(()), Ok(()), Err(3), Ok(()), Ok(())]);
        // Taking one of many frames and dropping the rest joins the workers.
        let many = frames.iter().cycle().take(40).cloned().map(Ok::<_, ()>);
        let mut it = DescribeAhead::new(many, |f| f, &p, 2);
        assert_eq!(it.workers(), 2);
        assert!(it.next().is_some_and(|r| r.is_ok()));
        drop(it);
    }

    #[test]
    fn a_describer_made_before_the_sides_were_enabled_gives_no_side_presence() {
        let model = crate::perception::model::resolve("robust").expect("built-in model");
        let mut p = Perception::new(&model, None, None).expect("model");
        let mut describer = p.describer();
        p.enable_sides();
        let frames = frames(2);
        for f in &frames {
            p.process_described(describer.describe(f))
                .expect("features");
            assert!(
                p.process_sides(f).is_none(),
                "no side descriptors, no side presence"
            );
        }
    }
}
