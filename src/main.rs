//! `odbot`: the command-line entry point. Parses arguments, sets up logging and dispatches to
//! `odbot::cli`. Exit status: 0 success, 2 bad usage or unreadable input, 1 runtime failure.

use clap::{Parser, Subcommand, ValueEnum};
use odbot::cli::Classify;
use odbot::perception::mlp::{DescriptorGroup, InputMask};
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
    /// The daemon: sources, perception, control, motor and MQTT until SIGTERM/SIGINT (or the
    /// end of the mission when configured). Without --config: the built-in simulation.
    Run {
        /// Configuration file (default: the built-in config/sim.toml).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Override a key: section.key=value (repeatable), applied after the file.
        #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
        set: Vec<String>,
    },
    /// Prints the built-in default configuration (config/sim.toml) with its comments.
    PrintDefaultConfig,
    /// The operator's station: a web page on this machine showing the robot's camera, map,
    /// presence and events, with e-stop, modes, manual driving and waypoint upload.
    #[cfg(feature = "station")]
    Station(odbot::cli::station::StationArgs),
    /// Records a hardware-in-the-loop fixture from the live daemon (see README).
    Record {
        /// Fixture directory to write.
        #[arg(long)]
        out: PathBuf,
        /// Configuration file (default: the built-in config/sim.toml).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Stop after this many seconds (otherwise at mission end or SIGINT).
        #[arg(long)]
        duration_s: Option<f64>,
        /// Operator script (commands.jsonl lines, t_ms from the start) played during the run.
        #[arg(long)]
        commands: Option<PathBuf>,
        /// One line on what the fixture shows (fixture.toml `description`).
        #[arg(long, default_value = "")]
        description: String,
        /// Override a key: section.key=value (repeatable), applied after the file.
        #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
        set: Vec<String>,
    },
    /// Replays a fixture on a virtual clock and compares with its golden trace (0 equal, 1 different, 2 bad fixture).
    Replay {
        /// Fixture directory.
        dir: PathBuf,
        /// Write the replayed trace here (`-` = stdout).
        #[arg(long)]
        trace: Option<PathBuf>,
        /// Also record what the replay consumed as a new fixture in this directory (its golden
        /// trace is this replay's).
        #[arg(long, value_name = "OUT_DIR")]
        record: Option<PathBuf>,
        /// Override a key over the fixture's configuration (repeatable).
        #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
        set: Vec<String>,
    },
    /// The closed loop in the simulated world: vision pipeline vs the ideal reference.
    Simulate {
        /// Scenario TOML (default: the thesis' Table 6, config/scenarios/table6.toml).
        #[arg(long)]
        scenario: Option<PathBuf>,
        /// Run N randomised scenarios instead and print success statistics.
        #[arg(long)]
        random: Option<usize>,
        /// Seed of the random scenarios.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Plot (SVG or PNG) of the routes, obstacles, turning points and presence.
        #[arg(long)]
        plot: Option<PathBuf>,
        /// Per-step trace CSV of every run.
        #[arg(long)]
        csv: Option<PathBuf>,
        /// Print the result as JSON.
        #[arg(long)]
        json: bool,
        #[arg(long, value_name = "NAME|PATH", help = odbot::perception::model::model_option_help())]
        model: Option<String>,
        /// Avoidance policy: `scenario` (as the scenario file says; the thesis' by default),
        /// `hysteresis` (turn until presence <= 0.35, then 1 m straight before navigating) or
        /// `freer-side` (left and right presence: turn away from the more obstructed side,
        /// commit until the centre is clear, never steer back into an obstacle in view).
        /// Default: `freer_side` with --random (the robot's default policy), otherwise
        /// `scenario` (Table 6 keeps the thesis' rule).
        #[arg(long, value_enum)]
        policy: Option<PolicyArg>,
        /// With --random: write one CSV row per scenario and controller (outcome, obstacle
        /// offsets from the path, collision circumstances).
        #[arg(long)]
        outcomes: Option<PathBuf>,
        /// With --random: run only the ideal reference (no rendering; seconds for 200).
        #[arg(long)]
        ideal_only: bool,
        /// With --random: start at this scenario index (scenario i is the same whatever N,
        /// so a batch can be split over processes).
        #[arg(long, default_value_t = 0)]
        first: usize,
        /// Hysteresis over the policy's own: once avoiding, keep avoiding until the centre
        /// presence is at or below this ([0, threshold]; = threshold is off).
        #[arg(long, value_name = "PRESENCE")]
        release_threshold: Option<f64>,
        /// Speed scaled by presence: full speed up to this centre presence, then slower
        /// ([0, threshold]; takes effect with --min-speed-fraction below 1).
        #[arg(long, value_name = "PRESENCE")]
        slow_from: Option<f64>,
        /// Speed scaled by presence: the fraction of the speed left at the threshold
        /// ([0.05, 1]; 1 = off).
        #[arg(long, value_name = "FRACTION")]
        min_speed_fraction: Option<f64>,
    },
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
    /// Writes one of the thesis' synthetic videos (c: training, d/e: test, v: validation
    /// stand-in, r1-r3: rendered approaches), or with `random` a randomised training set.
    Synth {
        /// c, d, e, v, r1, r2, r3, or random.
        kind: String,
        /// A directory (numbered PNG frames, lossless) or a .y4m file (4:4:4); for `random`
        /// the directory that gets one sub-directory per sequence.
        #[arg(long)]
        out: PathBuf,
        /// CSV of the desired presence per frame (not with `random`: each sequence has its
        /// own truth.csv).
        #[arg(long)]
        truth: Option<PathBuf>,
        /// `random`: the seed of the set (sequence i of a seed is the same whatever --count).
        #[arg(long)]
        seed: Option<u64>,
        /// `random`: number of sequences (60 cover every kind with every nuisance).
        #[arg(long)]
        count: Option<usize>,
        /// `random`: sequences rendered at once (default: the available cores).
        #[arg(long)]
        jobs: Option<usize>,
    },
    /// Per-frame features and obstacle presence of a recorded video (first frame = reference).
    Presence {
        /// Y4M file or `-` (stdin), MJPEG file, or a directory of frames.
        input: PathBuf,
        #[arg(long, value_name = "NAME|PATH", help = odbot::perception::model::model_option_help())]
        model: Option<String>,
        /// Write the per-frame CSV here instead of stdout.
        #[arg(long)]
        csv: Option<PathBuf>,
        /// Plot (SVG or PNG) of features, smoothed features and presence.
        #[arg(long)]
        plot: Option<PathBuf>,
        /// Truth: a CSV with columns frame and presence (prints the MSE and trend), or a
        /// `.txt` file with one 0/1 label per frame (prints ROC AUC, F1, accuracy, best F1).
        /// Default: the frame directory's own labels.txt, when it has one.
        #[arg(long)]
        truth: Option<PathBuf>,
        /// Decision threshold of the binary scores (avoidance.threshold).
        #[arg(long, default_value_t = odbot::eval::metrics::DEFAULT_THRESHOLD)]
        threshold: f64,
        /// Descriptor groups whose network inputs are zeroed: color, texture, edge.
        #[arg(long)]
        zero: Option<String>,
        /// Refresh the reference frame after FRAMES consecutive frames with presence below
        /// BELOW (thesis future work; off by default), e.g. `0.1:30`.
        #[arg(long, value_name = "BELOW:FRAMES")]
        refresh_reference: Option<String>,
        /// DCD extractor of the features: `exact` (conformance) or `fast` (colour histogram;
        /// the same decisions on 99.6 % of the test frames, the presence within 0.02 on 95.9 %:
        /// docs/performance.md); default: the path the model records.
        #[arg(long, value_name = "PATH", value_parser = ["exact", "fast"])]
        dcd_path: Option<String>,
        /// Threads describing frames at once (1-4; 0 = the available cores, at most 4). The
        /// output is the same whatever the count.
        #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u32).range(0..=4))]
        threads: u32,
    },
    /// Runs one model (or several: repeat `--model`) over many labelled sequences in
    /// parallel: a per-sequence table and totals over all frames (ROC AUC, F1, accuracy,
    /// best F1, MSE, trigger error, false triggers), with `--by` grouped by sequence kind
    /// and nuisance.
    ///
    /// INPUT: a frame directory (truth: labels.txt and/or truth.csv inside it), a NAME.y4m /
    /// NAME.mjpeg file (truth: NAME.truth.csv and/or NAME.labels.txt beside it), or a
    /// directory of such sequences (each sub-directory with frames and each video file in it).
    Evaluate {
        /// Sequences or directories of sequences.
        #[arg(required = true, value_name = "INPUT")]
        inputs: Vec<PathBuf>,
        #[arg(long, value_name = "NAME|PATH", help = odbot::perception::model::model_option_help())]
        model: Vec<String>,
        /// Group tables after the totals: `kind`, `nuisance` or `kind,nuisance`, from the
        /// index.csv that `odbot synth random` writes beside the sequences.
        #[arg(long, value_name = "kind|nuisance|kind,nuisance")]
        by: Option<String>,
        /// Leave out the per-sequence table: print only the totals and the groups.
        #[arg(long)]
        quiet_sequences: bool,
        /// Print the table and totals as one JSON object.
        #[arg(long, conflicts_with = "markdown")]
        json: bool,
        /// Print the totals and group tables as Markdown tables.
        #[arg(long)]
        markdown: bool,
        /// Write one CSV row per sequence (and model) here.
        #[arg(long)]
        csv: Option<PathBuf>,
        /// Write SVG plots here: roc.svg and presence_NAME.svg per sequence.
        #[arg(long)]
        plot_dir: Option<PathBuf>,
        /// Sequences evaluated at once (default: one per core).
        #[arg(long)]
        jobs: Option<usize>,
        /// Decision threshold (avoidance.threshold).
        #[arg(long, default_value_t = odbot::eval::metrics::DEFAULT_THRESHOLD)]
        threshold: f64,
    },
    /// Runs the thesis' experiments and writes a report (Markdown and HTML with figures).
    Report {
        /// Directory to write report.md, index.html and the figures into.
        #[arg(long, default_value = "report")]
        out: PathBuf,
        /// A small run for tests: every third frame, 2 restarts per hidden size.
        #[arg(long)]
        quick: bool,
        /// Master seed of the training runs.
        #[arg(long, default_value_t = odbot::report::DEFAULT_SEED)]
        seed: u64,
    },
    /// Trains and selects the presence network (thesis chapter 8) and writes the model file.
    Train {
        /// Model file to write.
        #[arg(long, default_value = "config/model.json")]
        out: PathBuf,
        /// Master seed of the 64 training restarts.
        #[arg(long, default_value_t = odbot::cli::train::DEFAULT_SEED)]
        seed: u64,
        /// JSON report of every candidate network and the selection.
        #[arg(long)]
        report: Option<PathBuf>,
        /// Plot (SVG or PNG) of the selected network's response on the training and validation sets.
        #[arg(long)]
        plot: Option<PathBuf>,
        /// Descriptor groups to zero (ablation): color, texture, edge.
        #[arg(long, value_delimiter = ',')]
        zero: Vec<String>,
        /// Recipe: thesis (video C, the thesis' rules; config/model.json) or robust
        /// (randomised sequences, conditioned features, the robust model's stream rules).
        #[arg(long, default_value = "thesis")]
        recipe: String,
        /// Override the recipe's feature set: senlet2006-table5, optionally with +half
        /// and/or +gain (frame conditioning, see README) and +scd (SCD colour features).
        #[arg(long)]
        features: Option<String>,
        /// Override the recipe's reference refresh (training features are computed with it,
        /// gated on the desired presence), e.g. `0.3:5`, or `off`.
        #[arg(long, value_name = "BELOW:FRAMES")]
        refresh_reference: Option<String>,
        /// Override the recipe's smoothing: presence = mean network output over this many
        /// frames (1 = none).
        #[arg(long)]
        smoothing: Option<u32>,
        /// Override the robust recipe's number of training sequences (a quick check).
        #[arg(long)]
        train_sequences: Option<usize>,
        /// Override the robust recipe's number of validation sequences.
        #[arg(long)]
        validation_sequences: Option<usize>,
        /// Override the recipe's restarts per hidden size.
        #[arg(long)]
        restarts: Option<usize>,
        /// Override the recipe's hidden sizes (both hidden layers get each size), e.g. 4,6,8.
        #[arg(long, value_delimiter = ',')]
        hidden_sizes: Vec<usize>,
        /// Override the recipe's largest number of weight updates per network.
        #[arg(long)]
        max_epochs: Option<usize>,
        /// Override the recipe's selection footage: a directory of sequences with labels.txt
        /// whose F1 at 0.55 ranks the networks in the selection's last step (robust:
        /// tests/fixtures/himax), or `none` for the thesis' slope similarity.
        #[arg(long, value_name = "DIR|none")]
        selection_footage: Option<PathBuf>,
    },
}

#[derive(Clone, Copy, ValueEnum)]
enum PolicyArg {
    Scenario,
    Hysteresis,
    #[value(name = "freer_side", alias = "freer-side")]
    FreerSide,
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

fn dispatch(command: Command) -> Result<(), odbot::cli::CliError> {
    match command {
        Command::Run { config, set } => odbot::cli::run::run(config.as_deref(), &set),
        Command::PrintDefaultConfig => odbot::cli::run::print_default_config(),
        #[cfg(feature = "station")]
        Command::Station(args) => odbot::cli::station::run(args),
        Command::Record {
            out,
            config,
            duration_s,
            commands,
            description,
            set,
        } => odbot::cli::record::run(odbot::cli::record::RecordArgs {
            out,
            config,
            duration_s,
            sets: set,
            commands,
            description,
        }),
        Command::Replay {
            dir,
            trace,
            record,
            set,
        } => odbot::cli::replay::run(&dir, trace.as_deref(), record.as_deref(), &set),
        Command::Descriptors {
            image,
            json,
            htd_mode,
        } => odbot::cli::descriptors::run(&image, json, htd_mode.into()),
        Command::Simulate {
            scenario,
            random,
            seed,
            plot,
            csv,
            json,
            model,
            policy,
            outcomes,
            ideal_only,
            first,
            release_threshold,
            slow_from,
            min_speed_fraction,
        } => odbot::cli::simulate::run(odbot::cli::simulate::SimulateArgs {
            scenario,
            random,
            seed,
            plot,
            csv,
            json,
            model,
            policy: match policy.unwrap_or(if random.is_some() {
                PolicyArg::FreerSide
            } else {
                PolicyArg::Scenario
            }) {
                PolicyArg::Scenario => odbot::cli::simulate::Policy::Scenario,
                PolicyArg::Hysteresis => odbot::cli::simulate::Policy::Hysteresis,
                PolicyArg::FreerSide => odbot::cli::simulate::Policy::FreerSide,
            },
            outcomes,
            ideal_only,
            first,
            options: odbot::cli::simulate::AvoidOptions {
                release_threshold,
                slow_from_presence: slow_from,
                min_speed_fraction,
            },
        }),
        Command::Gps { source, baud, json } => odbot::cli::gps::run(&source, baud, json),
        Command::Synth {
            kind,
            out,
            truth,
            seed,
            count,
            jobs,
        } => odbot::cli::synth::run(odbot::cli::synth::SynthArgs {
            kind: &kind,
            out: &out,
            truth: truth.as_deref(),
            seed,
            count,
            jobs,
        }),
        Command::Presence {
            input,
            model,
            csv,
            plot,
            truth,
            zero,
            refresh_reference,
            threshold,
            dcd_path,
            threads,
        } => {
            let threads = match threads {
                0 => odbot::perception::ahead::default_workers(),
                n => n as usize,
            };
            let refresh = refresh_reference
                .map(|r| odbot::cli::presence::parse_refresh(&r))
                .transpose()
                .bad_input()?;
            let zero = zero
                .map(|z| InputMask::parse_groups(&z))
                .transpose()
                .bad_input()?;
            odbot::cli::presence::run(odbot::cli::presence::PresenceArgs {
                input: &input,
                model: model.as_deref(),
                csv: csv.as_deref(),
                plot: plot.as_deref(),
                truth: truth.as_deref(),
                zero,
                refresh,
                threshold,
                dcd_path: dcd_path
                    .as_deref()
                    .and_then(odbot::vision::dcd::fast::DcdPath::parse),
                threads,
            })
        }
        Command::Evaluate {
            inputs,
            model,
            by,
            quiet_sequences,
            json,
            markdown,
            csv,
            plot_dir,
            jobs,
            threshold,
        } => odbot::cli::evaluate::run(odbot::cli::evaluate::EvaluateArgs {
            inputs: &inputs,
            models: &model,
            by: by.as_deref(),
            quiet_sequences,
            json,
            markdown,
            csv: csv.as_deref(),
            plot_dir: plot_dir.as_deref(),
            jobs,
            threshold,
        }),
        Command::Report { out, quick, seed } => {
            odbot::cli::report::run(&odbot::cli::report::ReportArgs { out, quick, seed })
        }
        Command::Train {
            out,
            seed,
            report,
            plot,
            zero,
            recipe,
            features,
            refresh_reference,
            smoothing,
            train_sequences,
            validation_sequences,
            restarts,
            hidden_sizes,
            max_epochs,
            selection_footage,
        } => {
            let zero = zero
                .iter()
                .map(|g| g.parse::<DescriptorGroup>())
                .collect::<Result<Vec<_>, _>>()
                .bad_input()?;
            let recipe = odbot::cli::train::recipe_from_args(&odbot::cli::train::RecipeArgs {
                recipe: &recipe,
                features: features.as_deref(),
                refresh_reference: refresh_reference.as_deref(),
                smoothing,
                train_sequences,
                validation_sequences,
                restarts,
                hidden_sizes: &hidden_sizes,
                max_epochs,
                selection_footage: selection_footage.as_deref(),
            })
            .bad_input()?;
            odbot::cli::train::run(&odbot::cli::train::TrainArgs {
                out,
                seed,
                report,
                plot,
                zero,
                recipe,
            })
        }
    }
}

/// Rust ignores SIGPIPE, so printing to a closed pipe (`odbot simulate ... | head`) fails
/// every `println!` with a panic. The one-shot commands take the Unix default instead: the
/// process ends quietly when its reader goes away. The daemon keeps SIGPIPE ignored: a
/// vanished log reader must never kill the robot's controller.
fn restore_default_sigpipe() {
    // SAFETY: called first thing in main, before any thread exists; signal(2) with SIG_DFL
    // has no other precondition.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

/// The commands that serve until a signal: `run`, `record` and `station`.
fn long_running(command: &Command) -> bool {
    #[cfg(feature = "station")]
    if matches!(command, Command::Station(_)) {
        return true;
    }
    matches!(command, Command::Run { .. } | Command::Record { .. })
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // Not for the long-running commands: a server writing to a socket its peer closed must
    // get EPIPE, not be killed (the station's pages close their connections at any time).
    if !long_running(&cli.command) {
        restore_default_sigpipe();
    }
    // `run` sets up logging from its configuration; every other command logs at info.
    if !matches!(cli.command, Command::Run { .. } | Command::Record { .. }) {
        odbot::cli::run::init_logging("info", odbot::config::LogFormat::Text);
    }
    let result = dispatch(cli.command);
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("odbot: {e}");
            ExitCode::from(e.exit_code())
        }
    }
}
