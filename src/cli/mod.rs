//! The `odbot` sub-commands: each module owns one command's argument handling and output, and
//! calls the library for the work. `main.rs` only parses and dispatches.

pub mod descriptors;
pub mod evaluate;
pub mod gps;
pub mod presence;
pub mod record;
pub mod replay;
pub mod report;
pub mod run;
pub mod simulate;
#[cfg(feature = "station")]
pub mod station;
pub mod synth;
pub mod synth_random;
pub mod train;

/// How a command failed, which decides the exit status (interfaces.md): 2 for bad usage, a
/// bad config or unreadable input (the message names the file and where), 1 for a failure
/// at run time.
#[derive(Debug)]
pub enum CliError {
    Input(anyhow::Error),
    Runtime(anyhow::Error),
}

impl CliError {
    pub fn exit_code(&self) -> u8 {
        match self {
            CliError::Input(_) => 2,
            CliError::Runtime(_) => 1,
        }
    }
}

impl std::fmt::Display for CliError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CliError::Input(e) | CliError::Runtime(e) => write!(f, "{e:#}"),
        }
    }
}

/// Sorts a command's failures into [`CliError`]: every `?` in a command says which kind its
/// error is, so a failure at run time never leaves with the bad-input status by default.
pub trait Classify<T> {
    /// The error is the user's input: a file, argument or config that cannot be used (exit 2).
    fn bad_input(self) -> Result<T, CliError>;
    /// The error happened while working on good input: an output that cannot be written, a
    /// device that fails mid-stream (exit 1).
    fn failed(self) -> Result<T, CliError>;
}

impl<T, E: Into<anyhow::Error>> Classify<T> for Result<T, E> {
    fn bad_input(self) -> Result<T, CliError> {
        self.map_err(|e| CliError::Input(e.into()))
    }

    fn failed(self) -> Result<T, CliError> {
        self.map_err(|e| CliError::Runtime(e.into()))
    }
}

/// The arguments of `odbot synth` (the thesis' videos, [`synth`]) and `odbot synth random`
/// ([`synth_random`]): one type for both, which the two modules share from here.
#[derive(Clone, Copy, Debug)]
pub struct SynthArgs<'a> {
    pub kind: &'a str,
    pub out: &'a std::path::Path,
    pub truth: Option<&'a std::path::Path>,
    pub seed: Option<u64>,
    pub count: Option<usize>,
    pub jobs: Option<usize>,
}
