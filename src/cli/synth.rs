//! `odbot synth c|d|e|v --out VIDEO --truth CSV`: writes one of the thesis' synthetic videos
//! (see [`crate::synth`]) as numbered PNG frames (a directory: lossless, what training uses)
//! or as Y4M 4:4:4 (`.y4m`), and its desired presence per frame. `odbot synth random` writes
//! a randomised training set instead ([`super::synth_random`]).

use super::{Classify, CliError};
use crate::synth::{self, SynthKind};
use crate::video::frames_dir::FrameDirWriter;
use crate::video::y4m::{WriteChroma, Y4mWriter};
use crate::video::FrameRate;
use anyhow::Context;
use std::io::Write;
use std::path::Path;

pub use super::SynthArgs;

/// An unknown video name or arguments that do not go with it are bad input (exit 2); an
/// output that cannot be written is a failure at run time (exit 1).
pub fn run(args: SynthArgs<'_>) -> Result<(), CliError> {
    if args.kind.eq_ignore_ascii_case("random") {
        return super::synth_random::run(args);
    }
    let kind = SynthKind::parse(args.kind)
        .with_context(|| {
            format!(
                "unknown synthetic video {:?}: use c, d, e, v, r1, r2, r3 or random",
                args.kind
            )
        })
        .bad_input()?;
    if args.seed.is_some() || args.count.is_some() || args.jobs.is_some() {
        return Err(anyhow::anyhow!(
            "--seed, --count and --jobs are for `odbot synth random`, not video {:?}",
            args.kind
        ))
        .bad_input();
    }
    let truth = args
        .truth
        .with_context(|| format!("video {:?} needs --truth CSV", args.kind))
        .bad_input()?;
    write(kind, args.out, truth).failed()
}

fn write(kind: SynthKind, out: &Path, truth: &Path) -> anyhow::Result<()> {
    let mut truth_file = std::io::BufWriter::new(
        std::fs::File::create(truth)
            .with_context(|| format!("{}: cannot create", truth.display()))?,
    );
    writeln!(truth_file, "frame,presence,side_px")?;
    let is_y4m = out
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("y4m"));
    let rate = FrameRate::new(10, 1).context("frame rate")?;
    let mut y4m = if is_y4m {
        Some(Y4mWriter::create(
            out,
            synth::WIDTH_PX,
            synth::HEIGHT_PX,
            WriteChroma::C444,
            rate,
        )?)
    } else {
        None
    };
    let mut dir = if is_y4m {
        None
    } else {
        Some(FrameDirWriter::create(out)?)
    };
    let mut n = 0;
    for (i, f) in synth::generate(kind).enumerate() {
        if let Some(w) = y4m.as_mut() {
            w.write_frame(&f.image)?;
        }
        if let Some(w) = dir.as_mut() {
            w.write_frame(&f.image)?;
        }
        writeln!(truth_file, "{i},{},{}", f.presence, f.side_px)?;
        n += 1;
    }
    if let Some(w) = y4m {
        w.finish()?;
    }
    truth_file.flush()?;
    eprintln!(
        "odbot: wrote video {} ({n} frames, 320x240) to {} and its desired presence to {}",
        kind.name().to_uppercase(),
        out.display(),
        truth.display()
    );
    Ok(())
}
