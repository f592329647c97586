//! Process exit codes of `kprl-run` (documented in the README and in `--help`).

use runtime::control::LoopError;

/// Why the process ends, and the code it ends with.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ExitKind {
    /// 0: the run finished (whether or not episodes succeeded).
    Ok = 0,
    /// 1: an unexpected internal error.
    Internal = 1,
    /// 2: bad command line or configuration (nothing was moved).
    Config = 2,
    /// 3: hardware missing or failing (camera, CAN interface, drive). The base was stopped.
    Hardware = 3,
    /// 4: fault stop: model/policy error or deadline overrun under `overrun_policy = "stop"`.
    /// The base was stopped.
    FaultStop = 4,
    /// 5: `--backend replay`: the replay diverged from the recording.
    Diverged = 5,
    /// 101: a panic (a bug). Not returned by `try_main`: Rust's runtime exits with 101 after
    /// unwinding, and while unwinding the drive base's drop guard sends zero velocity and
    /// IDLE to both axes (the release profile keeps `panic = "unwind"` for this).
    Panic = 101,
    /// 130: interrupted by Ctrl-C (SIGINT) or SIGTERM. The base was stopped first.
    Interrupted = 130,
}

impl ExitKind {
    pub fn code(self) -> i32 {
        self as i32
    }

    /// Exit kind for a loop fault (the loop has already stopped the base).
    pub fn of_loop_error(e: &LoopError) -> ExitKind {
        match e {
            LoopError::Interrupted => ExitKind::Interrupted,
            e if e.is_hardware() => ExitKind::Hardware,
            _ => ExitKind::FaultStop,
        }
    }
}

/// An error with the exit kind it should end the process with.
#[derive(Debug)]
pub struct Failure {
    pub kind: ExitKind,
    pub error: anyhow::Error,
    /// The control loop stopped the base before this error reached `main`.
    pub stopped_base: bool,
}

impl Failure {
    pub fn new(kind: ExitKind, error: impl Into<anyhow::Error>) -> Self {
        Failure {
            kind,
            error: error.into(),
            stopped_base: false,
        }
    }
    pub fn config(error: impl Into<anyhow::Error>) -> Self {
        Self::new(ExitKind::Config, error)
    }
    pub fn hardware(error: impl Into<anyhow::Error>) -> Self {
        Self::new(ExitKind::Hardware, error)
    }
}

impl From<LoopError> for Failure {
    fn from(e: LoopError) -> Self {
        Failure {
            stopped_base: true,
            ..Failure::new(ExitKind::of_loop_error(&e), e)
        }
    }
}

/// Text for the `--help` footer.
pub const EXIT_CODES_HELP: &str = "\
Exit codes:
  0    run finished
  1    internal error
  2    bad command line or configuration (nothing moved)
  3    hardware error: camera, CAN interface or drive missing or failing (base stopped)
  4    fault stop: model/policy error or deadline overrun with overrun_policy = \"stop\" (base stopped)
  5    replay diverged from the recording (--backend replay)
  101  panic (a bug): the drive's drop guard sent stop and IDLE to both axes while unwinding
  130  interrupted by Ctrl-C / SIGTERM (base stopped first)";
