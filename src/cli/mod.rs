//! The `odbot` sub-commands: each module owns one command's argument handling and output, and
//! calls the library for the work. `main.rs` only parses and dispatches.

pub mod descriptors;
pub mod gps;
pub mod presence;
pub mod record;
pub mod replay;
pub mod run;
pub mod simulate;
pub mod synth;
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

/// Errors from reading inputs are input errors unless a command says otherwise.
impl From<anyhow::Error> for CliError {
    fn from(e: anyhow::Error) -> Self {
        CliError::Input(e)
    }
}
