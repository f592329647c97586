//! kprl recording and replay.
//!
//! [`Recorder`] writes a run to an MCAP file that Foxglove opens. As the Foxglove SDK's
//! protobuf messages: camera frames and the goal image (`foxglove.RawImage`, rgb8, lossless
//! so a replay sees the very same pixels), keypoints and matches
//! (`foxglove.ImageAnnotations`) and the simulator's ground-truth pose
//! (`foxglove.PoseInFrame`). As JSON: the policy's action, logits, fusion weight, n_match and
//! the loop clock's readings (what a replay needs to take the same overrun decisions),
//! per-stage latencies, base commands and feedback, raw CAN frames (`--via-can`: per step,
//! and outside the steps the start-up, a faulting step with the episode's stop, and the
//! shutdown). And a `kprl.run` metadata record (model files and hashes, config, version,
//! seed). Channel list: [`schema::ALL_CHANNELS`]; the contract with replay:
//! `docs/recording.md`.
//!
//! [`Recording`] reads it back; `kprl-run --backend replay` re-runs perception and policy on
//! the recorded frames and compares.
//!
//! # What a SIGKILL leaves
//!
//! The file is written in zstd chunks. The writer thread closes a chunk and flushes the file
//! at least every [`RecorderConfig::flush_every`] (500 ms) and at every episode end, so a
//! killed run keeps every step handed to the writer more than ~`flush_every` before the
//! kill, in complete chunks; only the summary/footer and the chunk being built are lost.
//! [`Recording::open`] (and any linear MCAP reader, or `mcap recover`) reads such a file up
//! to its torn tail.

#[cfg(feature = "live")]
pub mod live;
pub mod read;
pub mod schema;
mod sdk;
pub mod writer;

pub use read::{RecordedEpisode, RecordedStep, Recording};
pub use writer::{
    unix_offset_ns, CanRecord, CanSink, EpisodeStart, Pose2, RecordReport, Recorder,
    RecorderConfig, StepSlot,
};

use std::path::PathBuf;

/// Recording errors (writer side).
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    // The io error is the source: anyhow's `{:#}` prints it after this text.
    #[error("{}: cannot create the recording (check that the directory exists and is writable)", path.display())]
    Create {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: writing the recording failed: {detail}", path.display())]
    Write { path: PathBuf, detail: String },
    /// `--live`: the server could not start.
    #[error("--live {addr}: {detail}")]
    Live { addr: String, detail: String },
}

/// Errors reading a recording back.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    #[error("{}: cannot read the recording (record one with `kprl-run --record FILE`)", path.display())]
    Open {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: not an MCAP file (bad magic); give a file written by `kprl-run --record`", path.display())]
    NotMcap { path: PathBuf },
    #[error("{}: corrupt recording: {detail}", path.display())]
    Corrupt { path: PathBuf, detail: String },
}
