//! `odbot synth random --seed S --count N --out DIR [--jobs J]`: renders sequences 0..N of
//! seed S of the randomised training data ([`crate::synth::random`]) on J threads and writes,
//! per sequence, `DIR/seq_NNNN/` with numbered PNG frames (the frame-directory layout every
//! command reads), `labels.txt` (one 0/1 collision label per frame), `truth.csv` and
//! `spec.json`, then `DIR/index.csv` listing the sequences.
//!
//! Each sequence is rendered by one thread from its own spec, so the files are the same bit
//! for bit whatever J is.

use super::{Classify, CliError, SynthArgs};
use crate::synth::random::{self, SequenceRenderer, SequenceSpec, TruthRow};
use crate::video::frames_dir::FrameDirWriter;
use anyhow::{anyhow, Context};
use std::io::Write;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Mutex;

/// Checks the arguments (exit 2), then writes the set (exit 1 when writing fails).
pub fn run(args: SynthArgs<'_>) -> Result<(), CliError> {
    let seed = args
        .seed
        .context("`odbot synth random` needs --seed S (the set's seed)")
        .bad_input()?;
    let count = args
        .count
        .filter(|&n| n > 0)
        .context("`odbot synth random` needs --count N with N >= 1 sequences")
        .bad_input()?;
    if args.truth.is_some() {
        return Err(anyhow!(
            "--truth is not for `odbot synth random`: every sequence gets its own truth.csv"
        ))
        .bad_input();
    }
    let jobs = match args.jobs {
        Some(0) => return Err(anyhow!("--jobs must be at least 1")).bad_input(),
        Some(j) => j,
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
    write_set(seed, count, args.out, jobs.min(count)).failed()
}

/// One line of `index.csv`.
struct Written {
    name: String,
    spec: SequenceSpec,
    frames: usize,
}

/// The name of sequence `index`'s directory.
pub fn sequence_name(index: usize) -> String {
    format!("seq_{index:04}")
}

fn write_set(seed: u64, count: usize, out: &Path, jobs: usize) -> anyhow::Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("{}: cannot create", out.display()))?;
    let t0 = std::time::Instant::now();
    eprintln!(
        "odbot synth: rendering {count} sequences of seed {seed} on {jobs} threads into {}",
        out.display()
    );
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let stop = AtomicBool::new(false);
    let first_error: Mutex<Option<anyhow::Error>> = Mutex::new(None);
    let written: Mutex<Vec<Option<Written>>> = Mutex::new((0..count).map(|_| None).collect());
    std::thread::scope(|scope| {
        for _ in 0..jobs {
            scope.spawn(|| {
                while !stop.load(Ordering::Relaxed) {
                    let index = next.fetch_add(1, Ordering::Relaxed);
                    if index >= count {
                        break;
                    }
                    let t = std::time::Instant::now();
                    match write_sequence(seed, index, out) {
                        Ok(w) => {
                            let n = done.fetch_add(1, Ordering::Relaxed) + 1;
                            eprintln!(
                                "  [{n:>w$}/{count}] {} {} / {}: {} frames ({:.1} s)",
                                w.name,
                                w.spec.kind.name(),
                                w.spec.primary.name(),
                                w.frames,
                                t.elapsed().as_secs_f64(),
                                w = count.to_string().len()
                            );
                            if let Ok(mut all) = written.lock() {
                                all[index] = Some(w);
                            }
                        }
                        Err(e) => {
                            stop.store(true, Ordering::Relaxed);
                            if let Ok(mut first) = first_error.lock() {
                                first.get_or_insert(e);
                            }
                        }
                    }
                }
            });
        }
    });
    if let Some(e) = first_error.into_inner().ok().flatten() {
        return Err(e);
    }
    let written = written
        .into_inner()
        .map_err(|_| anyhow!("a rendering thread panicked"))?;
    let index_path = out.join("index.csv");
    let mut index = std::io::BufWriter::new(
        std::fs::File::create(&index_path)
            .with_context(|| format!("{}: cannot create", index_path.display()))?,
    );
    writeln!(index, "name,kind,primary_nuisance,frames")?;
    let mut frames = 0;
    for w in written.iter() {
        let w = w.as_ref().context("a sequence was not written")?;
        writeln!(
            index,
            "{},{},{},{}",
            w.name,
            w.spec.kind.name(),
            w.spec.primary.name(),
            w.frames
        )?;
        frames += w.frames;
    }
    index
        .flush()
        .with_context(|| format!("{}: cannot write", index_path.display()))?;
    let secs = t0.elapsed().as_secs_f64();
    eprintln!(
        "odbot synth: wrote {count} sequences, {frames} frames in {secs:.1} s ({:.1} frames/s) and {}",
        frames as f64 / secs.max(1e-9),
        index_path.display()
    );
    Ok(())
}

/// Renders sequence `index` and writes its directory.
fn write_sequence(seed: u64, index: usize, out: &Path) -> anyhow::Result<Written> {
    let spec = random::spec(seed, index);
    let name = sequence_name(index);
    let dir = out.join(&name);
    let renderer = SequenceRenderer::new(&spec).with_context(|| name.clone())?;
    let mut frames = FrameDirWriter::create(&dir)?;
    let mut truth = Vec::with_capacity(renderer.frame_count());
    for i in 0..renderer.frame_count() {
        let img = renderer.frame(i).with_context(|| name.clone())?;
        frames.write_frame(&img)?;
        truth.push(renderer.truth(i));
    }
    write_text(&dir.join("labels.txt"), &labels_txt(&truth))?;
    write_text(&dir.join("truth.csv"), &truth_csv(&truth))?;
    let json = serde_json::to_string_pretty(&spec)?;
    write_text(&dir.join("spec.json"), &(json + "\n"))?;
    Ok(Written {
        name,
        frames: truth.len(),
        spec,
    })
}

fn write_text(path: &Path, text: &str) -> anyhow::Result<()> {
    std::fs::write(path, text).with_context(|| format!("{}: cannot write", path.display()))
}

/// One 0/1 collision label per line, as the public collision data sets ship them.
fn labels_txt(truth: &[TruthRow]) -> String {
    truth
        .iter()
        .map(|r| if r.collision { "1\n" } else { "0\n" })
        .collect()
}

/// The truth table: `presence` is what `odbot presence --truth` reads; an empty distance
/// means the path is clear.
fn truth_csv(truth: &[TruthRow]) -> String {
    let mut s = String::from("frame,presence,distance_m,collision,left_presence,right_presence\n");
    for r in truth {
        let distance = r.distance_m.map_or(String::new(), |d| format!("{d:.4}"));
        s.push_str(&format!(
            "{},{:.6},{},{},{:.6},{:.6}\n",
            r.frame,
            r.presence,
            distance,
            u8::from(r.collision),
            r.left_presence,
            r.right_presence
        ));
    }
    s
}
