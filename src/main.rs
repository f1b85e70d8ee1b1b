//! `odbot`: the command-line entry point. Parses arguments, sets up logging and dispatches to
//! `odbot::cli`. Exit status: 0 success, 2 bad usage or unreadable input, 1 runtime failure.

use clap::{Parser, Subcommand, ValueEnum};
use odbot::vision::htd::HtdMode;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "odbot",
    version,
    about = "OdBot 2 rover controller: MPEG-7 vision obstacle avoidance"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// MPEG-7 DCD, HTD, EHD and SCD of the six regions of one image.
    Descriptors {
        /// Image file (PNG for conformance; JPEG decoders differ).
        image: PathBuf,
        /// Print the golden-reference JSON layout instead of a table.
        #[arg(long)]
        json: bool,
        /// HTD mode: `xm` (top-left 128x128, refuses smaller regions) or `resample`.
        #[arg(long, value_enum, default_value_t = HtdModeArg::Resample)]
        htd_mode: HtdModeArg,
    },
    /// Prints the positions a GPS receiver (serial device) or an NMEA log delivers.
    Gps {
        /// A serial character device (e.g. /dev/ttyUSB0) or an NMEA log file.
        source: PathBuf,
        /// Baud rate of a serial receiver.
        #[arg(long, default_value_t = 9600)]
        baud: u32,
        /// One JSON object per position, then a summary object.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Clone, Copy, ValueEnum)]
enum HtdModeArg {
    Xm,
    Resample,
}

impl From<HtdModeArg> for HtdMode {
    fn from(m: HtdModeArg) -> Self {
        match m {
            HtdModeArg::Xm => HtdMode::Xm,
            HtdModeArg::Resample => HtdMode::Resample,
        }
    }
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Descriptors {
            image,
            json,
            htd_mode,
        } => odbot::cli::descriptors::run(&image, json, htd_mode.into()),
        Command::Gps { source, baud, json } => odbot::cli::gps::run(&source, baud, json),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("odbot: {e:#}");
            ExitCode::from(2)
        }
    }
}
