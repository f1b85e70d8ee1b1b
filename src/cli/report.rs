//! `odbot report [--out DIR] [--quick] [--seed S]`: runs the thesis' experiments
//! ([`crate::report`]) and writes `DIR/report.md`, `DIR/index.html` and their figures, with
//! progress on stderr and the headline numbers and wall time at the end.
//!
//! Everything it reads is embedded (videos, models, the Table 6 scenario), so the only
//! failures are at run time (exit 1): an output directory that cannot be written, or a
//! computation that fails. Bad arguments are clap's (exit 2).

use super::{Classify, CliError};
use crate::report::{self, ReportOptions};
use std::path::PathBuf;

/// What `odbot report` was asked for.
#[derive(Clone, Debug)]
pub struct ReportArgs {
    pub out: PathBuf,
    pub quick: bool,
    pub seed: u64,
}

pub fn run(args: &ReportArgs) -> Result<(), CliError> {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    eprintln!(
        "odbot report: {} run, seed {}, {threads} threads, writing {}",
        if args.quick { "quick" } else { "full" },
        args.seed,
        args.out.display()
    );
    let t0 = std::time::Instant::now();
    let progress = |line: &str| eprintln!("odbot report: {line}");
    let summary = report::run(
        &ReportOptions {
            out_dir: args.out.clone(),
            quick: args.quick,
            seed: args.seed,
            threads,
        },
        &progress,
    )
    .failed()?;
    for line in &summary.headline {
        eprintln!("  {line}");
    }
    eprintln!(
        "odbot report: {} files written to {} in {:.1} s; open {}",
        summary.files.len(),
        args.out.display(),
        t0.elapsed().as_secs_f64(),
        args.out.join("index.html").display()
    );
    Ok(())
}
