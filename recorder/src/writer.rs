//! The recorder: a pool of preallocated step slots, a bounded queue and a writer thread.
//!
//! Invariants:
//! - The loop thread never waits for the disk. [`Recorder::record_step`] takes a free slot
//!   from the pool, copies the step into it (memcpy of the frame, fixed-size arrays for the
//!   rest) and `try_send`s it; with no free slot or a full queue the step is **dropped and
//!   counted** ([`Recorder::dropped`]). Slots come back from the writer thread, so recording
//!   a step allocates nothing (tested in `tests/record_replay.rs` with a counting allocator).
//! - Episode start/end messages are rare and needed for replay, so they are never dropped:
//!   they are sent with a blocking `send` between episodes, when the base is stopped.
//! - The writer thread finishes the current MCAP chunk (zstd-compressed) at least every
//!   `flush_every` and flushes the file, so a process killed with SIGKILL leaves a file whose
//!   completed chunks are readable (see the crate docs for the exact guarantee).
//! - A write error stops writing (the run goes on); it is reported by [`Recorder::finish`].

use crate::schema::{self, ChannelDef};
use crate::{sdk, RecordError};
use foxglove::Encode;
use heapless::Vec as HVec;
use runtime::control::{StepOutcome, StepView};
use runtime::features::MAX_KEYPOINTS;
use runtime::msg::{Action, BaseStatus, Frame, MotionReport};
use runtime::stats::Stage;
use serde::Serialize;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, SyncSender, TryRecvError, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// Recorder settings.
#[derive(Clone, Debug)]
pub struct RecorderConfig {
    /// Camera frame size (every slot holds one frame of this size).
    pub width: u32,
    pub height: u32,
    /// Steps the queue holds before steps are dropped.
    pub queue_len: usize,
    /// Longest time between chunk flushes (bounds what a SIGKILL loses).
    pub flush_every: Duration,
    /// Target uncompressed chunk size in bytes.
    pub chunk_size: u64,
    /// Raw CAN frames recorded per step at most (0: none per step).
    pub can_frames_per_step: usize,
    /// Raw CAN frames arrive in batches from a bus monitor thread ([`Recorder::can_sink`]).
    pub can_monitor: bool,
    /// Record ground-truth pose (simulator).
    pub sim_pose: bool,
}

impl RecorderConfig {
    pub fn new(width: u32, height: u32) -> Self {
        RecorderConfig {
            width,
            height,
            queue_len: 64,
            flush_every: Duration::from_millis(500),
            chunk_size: 1 << 20,
            can_frames_per_step: 0,
            can_monitor: false,
            sim_pose: false,
        }
    }
}

/// A planar ground-truth pose (simulator): metres and radians, counter-clockwise yaw.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Pose2 {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

/// One raw CAN frame (recorded in `--via-can` runs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CanRecord {
    pub t_ns: u64,
    pub id: u16,
    pub rtr: bool,
    pub len: u8,
    pub data: [u8; 8],
    pub sender: &'static str,
}

/// Everything recorded for one step, in buffers allocated once.
pub struct StepSlot {
    pub sequence: u32,
    pub episode: u32,
    pub record: runtime::control::StepRecord,
    pub outcome: StepOutcome,
    pub motion: MotionReport,
    pub status: BaseStatus,
    pub frame: Frame,
    /// Observation keypoints (x, y) in pixels.
    pub keypoints: HVec<[f32; 2], MAX_KEYPOINTS>,
    /// Goal keypoints (x, y), pixels: filled at step 0 of an episode only.
    pub goal_keypoints: HVec<[f32; 2], MAX_KEYPOINTS>,
    /// Matches: observation (x, y) and goal (x, y), pixels.
    pub matches: HVec<[f32; 4], MAX_KEYPOINTS>,
    /// Ground-truth pose when the frame was captured (simulator).
    pub pose: Option<Pose2>,
    /// Raw CAN frames during this step; capacity fixed at construction.
    pub can: Vec<CanRecord>,
    pub can_overflow: u32,
}

impl StepSlot {
    fn new(cfg: &RecorderConfig) -> Box<Self> {
        let mut frame = Frame::new(cfg.width, cfg.height);
        // Touch every page now (a fresh zeroed buffer is mapped lazily), so the first copy
        // into this slot on the loop thread takes no page faults.
        std::hint::black_box(&mut frame.rgb[..]).fill(0);
        Box::new(StepSlot {
            sequence: 0,
            episode: 0,
            record: Default::default(),
            outcome: StepOutcome::Moved,
            motion: MotionReport::default(),
            status: BaseStatus::default(),
            frame,
            keypoints: HVec::new(),
            goal_keypoints: HVec::new(),
            matches: HVec::new(),
            pose: None,
            can: Vec::with_capacity(cfg.can_frames_per_step),
            can_overflow: 0,
        })
    }

    /// Appends CAN frames up to the slot's capacity (the rest are counted, not stored).
    pub fn push_can(&mut self, frames: impl IntoIterator<Item = CanRecord>) {
        for f in frames {
            if self.can.len() < self.can.capacity() {
                self.can.push(f);
            } else {
                self.can_overflow += 1;
            }
        }
    }
}

/// What a backend says about an episode when it starts.
pub struct EpisodeStart {
    pub index: u32,
    /// Wall-clock-free loop time of the start, nanoseconds on the loop clock.
    pub t_ns: u64,
    pub goal: Frame,
    /// Backend-specific description (simulator: scene, start and goal pose).
    pub info: serde_json::Value,
}

enum Msg {
    Step(Box<StepSlot>),
    Episode(Box<EpisodeStart>),
    EpisodeEnd(u64, schema::EpisodeEndMsg),
    /// Frames not tied to a recorded step: from a bus monitor thread, or the loop's frames
    /// outside the steps (start-up, a faulting step and the episode's stop, shutdown).
    Can {
        episode: u32,
        step: Option<u32>,
        when: &'static str,
        frames: Vec<CanRecord>,
    },
    Finish,
}

/// Hands raw CAN frames from a bus monitor thread to the writer (cheap to clone, `Send`).
/// Never blocks: when the queue is full the batch is dropped and counted.
#[derive(Clone)]
pub struct CanSink {
    tx: SyncSender<Msg>,
    shared: Arc<Shared>,
}

impl CanSink {
    /// Queues `frames`; returns false (and counts them) when they were dropped.
    pub fn send(&self, frames: Vec<CanRecord>) -> bool {
        let n = frames.len() as u64;
        let episode = self.shared.episode.load(Ordering::Relaxed);
        let msg = Msg::Can {
            episode,
            step: None,
            when: "monitor",
            frames,
        };
        match self.tx.try_send(msg) {
            Ok(()) => true,
            Err(_) => {
                self.shared.can_dropped.fetch_add(n, Ordering::Relaxed);
                false
            }
        }
    }
}

/// Messages written per channel, drops and the file, after [`Recorder::finish`].
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct RecordReport {
    pub path: PathBuf,
    pub steps_recorded: u64,
    pub steps_dropped: u64,
    pub messages: BTreeMap<String, u64>,
    pub bytes: u64,
}

struct Shared {
    // Boxed: a slot (~2 KB of fixed arrays besides the frame) moves between the pool, the
    // queue and the writer as one pointer.
    #[allow(clippy::vec_box)]
    pool: Mutex<Vec<Box<StepSlot>>>,
    /// Steps dropped by the loop side (read by the writer for the final metadata).
    dropped: AtomicU64,
    /// CAN frames from a monitor dropped because the queue was full.
    can_dropped: AtomicU64,
    /// Current episode (for monitor batches).
    episode: AtomicU32,
    /// Steps the writer has written (their slots are back in the pool).
    written: AtomicU64,
}

/// The loop-side handle. See the module docs.
pub struct Recorder {
    shared: Arc<Shared>,
    tx: Option<SyncSender<Msg>>,
    thread: Option<JoinHandle<Result<RecordReport, RecordError>>>,
    path: PathBuf,
    /// Added to loop-clock nanoseconds to get UNIX nanoseconds (log_time).
    pub unix_offset_ns: u64,
    sequence: u32,
    episode: u32,
    sent: u64,
    sim_pose: bool,
}

/// UNIX-time offset of a loop clock that reads `now_ns` at this moment.
pub fn unix_offset_ns(now_ns: u64) -> u64 {
    let unix = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0);
    unix.saturating_sub(now_ns)
}

impl Recorder {
    /// Creates `path`, writes the header and the `kprl.run` metadata, registers the channels
    /// and starts the writer thread. `unix_offset_ns` maps loop-clock time to UNIX time.
    pub fn create(
        path: &Path,
        cfg: RecorderConfig,
        metadata: BTreeMap<String, String>,
        unix_offset_ns: u64,
    ) -> Result<Recorder, RecordError> {
        let file = File::create(path).map_err(|e| RecordError::Create {
            path: path.to_path_buf(),
            source: e,
        })?;
        let mcap_err = |e: mcap::McapError| RecordError::Write {
            path: path.to_path_buf(),
            detail: e.to_string(),
        };
        let mut w = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .chunk_size(Some(cfg.chunk_size))
            .profile("")
            .library(format!("kprl-recorder {}", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::with_capacity(1 << 16, file))
            .map_err(mcap_err)?;
        w.write_metadata(&mcap::records::Metadata {
            name: schema::METADATA_RUN.into(),
            metadata,
        })
        .map_err(mcap_err)?;
        let mut ids = BTreeMap::new();
        for c in schema::ALL_CHANNELS {
            if (c.topic == schema::SIM_POSE.topic && !cfg.sim_pose)
                || (c.topic == schema::CAN.topic
                    && cfg.can_frames_per_step == 0
                    && !cfg.can_monitor)
            {
                continue;
            }
            let (name, encoding, data) = c.mcap_schema();
            let sid = w.add_schema(&name, &encoding, &data).map_err(mcap_err)?;
            let cid = w
                .add_channel(sid, c.topic, c.message_encoding(), &BTreeMap::new())
                .map_err(mcap_err)?;
            ids.insert(c.topic, cid);
        }
        // The schema and channel records go into the first chunk: flush it now so even a
        // run killed in its first steps leaves a file that names its channels.
        w.flush().map_err(mcap_err)?;

        Self::spawn(
            WriterState::new(w, ids, path.to_path_buf(), unix_offset_ns),
            &cfg,
            path,
            unix_offset_ns,
        )
    }

    /// Starts the writer thread on `out` with the pool and queue of `cfg`: everything but the
    /// output is shared by the MCAP file and the live server.
    pub(crate) fn spawn<O: Output>(
        out: O,
        cfg: &RecorderConfig,
        path: &Path,
        unix_offset_ns: u64,
    ) -> Result<Recorder, RecordError> {
        let n_slots = cfg.queue_len + 2;
        let shared = Arc::new(Shared {
            pool: Mutex::new((0..n_slots).map(|_| StepSlot::new(cfg)).collect()),
            dropped: AtomicU64::new(0),
            can_dropped: AtomicU64::new(0),
            episode: AtomicU32::new(0),
            written: AtomicU64::new(0),
        });
        let (tx, rx) = mpsc::sync_channel(cfg.queue_len);
        let thread = {
            let shared = shared.clone();
            let flush_every = cfg.flush_every;
            std::thread::Builder::new()
                .name(O::THREAD_NAME.into())
                .spawn(move || writer_thread(out, rx, shared, flush_every))
                .map_err(|e| RecordError::Create {
                    path: path.to_path_buf(),
                    source: e,
                })?
        };
        Ok(Recorder {
            shared,
            tx: Some(tx),
            thread: Some(thread),
            path: path.to_path_buf(),
            unix_offset_ns,
            sequence: 0,
            episode: 0,
            sent: 0,
            sim_pose: cfg.sim_pose,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Steps dropped so far (no free slot, or the queue was full).
    pub fn dropped(&self) -> u64 {
        self.shared.dropped.load(Ordering::Relaxed)
    }

    fn count_drop(&self) {
        self.shared.dropped.fetch_add(1, Ordering::Relaxed);
    }

    /// A sender for a CAN bus monitor thread (see [`CanSink`]); `None` after a failure.
    pub fn can_sink(&self) -> Option<CanSink> {
        self.tx.as_ref().map(|tx| CanSink {
            tx: tx.clone(),
            shared: self.shared.clone(),
        })
    }

    /// Steps handed to the writer so far.
    pub fn sent(&self) -> u64 {
        self.sent
    }

    /// Steps the writer thread has written so far (each slot is back in the pool before this
    /// counts it). `sent() - steps_written()` steps are queued.
    pub fn steps_written(&self) -> u64 {
        self.shared.written.load(Ordering::Acquire)
    }

    /// Records CAN frames that belong to no recorded step: `when` is `"start-up"`,
    /// `"episode-end"` (after the last completed step: a faulting step's frames and the
    /// stop) or `"shutdown"` (the drop guard's stop and IDLE); `step` the step they happened
    /// in, if any. Blocks until the queue has room (outside the steps only; never dropped).
    pub fn record_can(&mut self, when: &'static str, step: Option<u32>, frames: Vec<CanRecord>) {
        if frames.is_empty() {
            return;
        }
        if let Some(tx) = &self.tx {
            let _ = tx.send(Msg::Can {
                episode: self.episode,
                step,
                when,
                frames,
            });
        }
    }

    /// Starts an episode: writes its goal image, goal keypoints and description. Blocks until
    /// the queue has room (between episodes only; never dropped).
    pub fn begin_episode(&mut self, mut ep: EpisodeStart) {
        self.episode = ep.index;
        self.shared.episode.store(ep.index, Ordering::Relaxed);
        ep.info = match ep.info {
            serde_json::Value::Object(mut m) => {
                m.insert("sequence_start".into(), self.sequence.into());
                serde_json::Value::Object(m)
            }
            other => other,
        };
        if let Some(tx) = &self.tx {
            let _ = tx.send(Msg::Episode(Box::new(ep)));
        }
    }

    /// Ends the current episode with its result (never dropped).
    pub fn end_episode(&mut self, t_ns: u64, result: schema::EpisodeEndMsg) {
        if let Some(tx) = &self.tx {
            let _ = tx.send(Msg::EpisodeEnd(t_ns, result));
        }
    }

    /// Records one step: copies `view` (and what `extra` adds, e.g. CAN frames) into a free
    /// slot and queues it. Never blocks; never allocates. Returns false when it was dropped.
    pub fn record_step(
        &mut self,
        view: &StepView<'_>,
        pose: Option<Pose2>,
        extra: impl FnOnce(&mut StepSlot),
    ) -> bool {
        let sequence = self.sequence;
        self.sequence += 1;
        let slot = self
            .shared
            .pool
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .pop();
        let Some(mut slot) = slot else {
            self.count_drop();
            return false;
        };
        slot.sequence = sequence;
        slot.episode = self.episode;
        slot.record = *view.record;
        slot.outcome = view.outcome;
        slot.motion = *view.motion;
        slot.status = view.status;
        slot.goal_keypoints.clear();
        if view.record.step == 0 {
            for k in &view.goal.keypoints {
                let _ = slot.goal_keypoints.push([k.x, k.y]);
            }
        }
        slot.frame.copy_from(view.frame);
        slot.keypoints.clear();
        for k in &view.observation.keypoints {
            let _ = slot.keypoints.push([k.x, k.y]);
        }
        slot.matches.clear();
        for p in &view.matches.pairs {
            let (o, g) = (
                view.observation.keypoints.get(p.obs as usize),
                view.goal.keypoints.get(p.goal as usize),
            );
            if let (Some(o), Some(g)) = (o, g) {
                let _ = slot.matches.push([o.x, o.y, g.x, g.y]);
            }
        }
        slot.pose = if self.sim_pose { pose } else { None };
        slot.can.clear();
        slot.can_overflow = 0;
        extra(&mut slot);
        let Some(tx) = &self.tx else {
            self.give_back(slot);
            self.count_drop();
            return false;
        };
        match tx.try_send(Msg::Step(slot)) {
            Ok(()) => {
                self.sent += 1;
                true
            }
            Err(TrySendError::Full(Msg::Step(s)) | TrySendError::Disconnected(Msg::Step(s))) => {
                self.give_back(s);
                self.count_drop();
                false
            }
            Err(_) => {
                self.count_drop();
                false
            }
        }
    }

    fn give_back(&self, slot: Box<StepSlot>) {
        self.shared
            .pool
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .push(slot);
    }

    /// Drains the queue, writes the `kprl.recording` metadata and the MCAP summary and footer,
    /// and closes the file.
    pub fn finish(mut self) -> Result<RecordReport, RecordError> {
        // An explicit Finish (not just closing the channel): a CanSink clone may still hold a
        // sender. Everything queued before it is written first.
        if let Some(tx) = self.tx.take() {
            let _ = tx.send(Msg::Finish);
        }
        let thread = self.thread.take().expect("finish consumes the recorder");
        let mut report = thread.join().map_err(|_| RecordError::Write {
            path: self.path.clone(),
            detail: "the writer thread panicked".into(),
        })??;
        report.steps_dropped = self.dropped();
        Ok(report)
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        // Dropped without finish (an error path): still close the file properly.
        if let Some(tx) = self.tx.take() {
            let _ = tx.send(Msg::Finish);
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

struct WriterState {
    w: Option<mcap::Writer<BufWriter<File>>>,
    ids: BTreeMap<&'static str, u16>,
    path: PathBuf,
    unix_offset_ns: u64,
    buf: Vec<u8>,
    counts: BTreeMap<String, u64>,
    steps: u64,
    error: Option<String>,
}

fn outcome_name(o: StepOutcome) -> &'static str {
    match o {
        StepOutcome::Moved => "moved",
        StepOutcome::Skipped => "skipped",
        StepOutcome::Arrived => "arrived",
    }
}

impl WriterState {
    fn new(
        w: mcap::Writer<BufWriter<File>>,
        ids: BTreeMap<&'static str, u16>,
        path: PathBuf,
        unix_offset_ns: u64,
    ) -> Self {
        WriterState {
            w: Some(w),
            ids,
            path,
            unix_offset_ns,
            buf: Vec::with_capacity(1 << 18),
            counts: BTreeMap::new(),
            steps: 0,
            error: None,
        }
    }

    fn fail(&mut self, detail: String) {
        if self.error.is_none() {
            self.error = Some(detail);
        }
        // Stop writing; the loop keeps running. The file keeps what was flushed.
        self.w = None;
    }

    /// Writes `self.buf` to `c` at loop time `t_ns`.
    fn emit(&mut self, c: ChannelDef, sequence: u32, t_ns: u64) {
        let Some(&channel_id) = self.ids.get(c.topic) else {
            return;
        };
        let Some(w) = self.w.as_mut() else { return };
        let log_time = t_ns + self.unix_offset_ns;
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence,
            log_time,
            publish_time: log_time,
        };
        match w.write_to_known_channel(&header, &self.buf) {
            Ok(()) => *self.counts.entry(c.topic.to_string()).or_insert(0) += 1,
            Err(e) => self.fail(format!("{}: {e}", c.topic)),
        }
    }

    fn json<T: Serialize>(&mut self, c: ChannelDef, sequence: u32, t_ns: u64, msg: &T) {
        self.buf.clear();
        if let Err(e) = serde_json::to_writer(&mut self.buf, msg) {
            self.fail(format!("{}: encoding: {e}", c.topic));
            return;
        }
        self.emit(c, sequence, t_ns);
    }

    /// Writes a Foxglove SDK message (protobuf) to `c`.
    fn sdk<T: Encode>(&mut self, c: ChannelDef, sequence: u32, t_ns: u64, msg: &T) {
        self.buf.clear();
        if let Err(e) = msg.encode(&mut self.buf) {
            self.fail(format!("{}: encoding: {e}", c.topic));
            return;
        }
        self.emit(c, sequence, t_ns);
    }

    fn image(&mut self, c: ChannelDef, sequence: u32, t_ns: u64, frame: &Frame, id: &str) {
        let img = sdk::image(frame, id, t_ns + self.unix_offset_ns);
        self.sdk(c, sequence, t_ns, &img);
    }

    fn step(&mut self, s: &StepSlot) {
        let t = s.record.t0.as_nanos();
        let unix = t + self.unix_offset_ns;
        let (seq, ep, step) = (s.sequence, s.episode, s.record.step);
        self.image(schema::CAMERA_IMAGE, seq, t, &s.frame, "camera");
        if s.record.step == 0 {
            // The goal's keypoints are known once the loop extracted them (step 0).
            let ann = sdk::goal_annotations(s, unix);
            self.sdk(schema::GOAL_ANNOTATIONS, seq, t, &ann);
        }
        let ann = sdk::camera_annotations(s, unix);
        self.sdk(schema::CAMERA_ANNOTATIONS, seq, t, &ann);

        let m = step_messages(s);
        self.json(schema::POLICY, seq, t, &m.policy);
        self.json(schema::LATENCY, seq, t, &m.latency);
        self.json(schema::COMMAND, seq, t, &m.command);
        self.json(schema::FEEDBACK, seq, t, &m.feedback);

        if let Some(p) = s.pose {
            self.sdk(schema::SIM_POSE, seq, t, &sdk::pose(p, unix));
        }

        if s.can.capacity() > 0 {
            self.can(seq, t, ep, Some(step), "step", s.can_overflow, &s.can);
        }
        self.steps += 1;
    }

    #[allow(clippy::too_many_arguments)]
    fn can(
        &mut self,
        seq: u32,
        t: u64,
        ep: u32,
        step: Option<u32>,
        when: &str,
        overflow: u32,
        frames: &[CanRecord],
    ) {
        let msg = can_message(ep, step, when, overflow, frames);
        self.json(schema::CAN, seq, t, &msg);
    }

    fn episode(&mut self, e: &EpisodeStart) {
        let seq = e
            .info
            .get("sequence_start")
            .and_then(|v| v.as_u64())
            .unwrap_or(0) as u32;
        let msg = schema::EpisodeMsg {
            index: e.index,
            sequence_start: seq,
            info: e.info.clone(),
        };
        self.json(schema::EPISODE_START, seq, e.t_ns, &msg);
        self.image(schema::GOAL_IMAGE, seq, e.t_ns, &e.goal, "goal");
    }

    fn flush(&mut self) {
        if let Some(w) = self.w.as_mut() {
            if let Err(e) = w.flush() {
                self.fail(format!("flushing: {e}"));
            }
        }
    }

    fn finish(mut self, dropped: u64, can_dropped: u64) -> Result<RecordReport, RecordError> {
        let path = self.path.clone();
        if let Some(err) = self.error.take() {
            return Err(RecordError::Write { path, detail: err });
        }
        let Some(mut w) = self.w.take() else {
            return Err(RecordError::Write {
                path,
                detail: "writer closed".into(),
            });
        };
        let err = |e: mcap::McapError| RecordError::Write {
            path: self.path.clone(),
            detail: e.to_string(),
        };
        let mut result = BTreeMap::new();
        result.insert("steps_recorded".to_string(), self.steps.to_string());
        result.insert("steps_dropped".to_string(), dropped.to_string());
        if self.ids.contains_key(schema::CAN.topic) {
            result.insert("can_frames_dropped".to_string(), can_dropped.to_string());
        }
        for (k, v) in &self.counts {
            result.insert(format!("messages{k}"), v.to_string());
        }
        w.write_metadata(&mcap::records::Metadata {
            name: schema::METADATA_RESULT.into(),
            metadata: result,
        })
        .map_err(err)?;
        w.finish().map_err(err)?;
        let file = w.into_inner();
        let bytes = file
            .into_inner()
            .map_err(|e| RecordError::Write {
                path: self.path.clone(),
                detail: e.error().to_string(),
            })?
            .metadata()
            .map(|m| m.len())
            .unwrap_or(0);
        Ok(RecordReport {
            path: self.path.clone(),
            steps_recorded: self.steps,
            steps_dropped: dropped,
            messages: self.counts.clone(),
            bytes,
        })
    }
}

/// kprl's own per-step messages (JSON): the same for the file and the live server.
pub(crate) struct StepMessages {
    pub policy: schema::PolicyMsg,
    pub latency: schema::LatencyMsg,
    pub command: schema::CommandMsg,
    pub feedback: schema::FeedbackMsg,
}

pub(crate) fn step_messages(s: &StepSlot) -> StepMessages {
    let t = s.record.t0.as_nanos();
    let (ep, step) = (s.episode, s.record.step);
    let out = &s.record.output;
    let w = s.record.w_global;
    // The loop read its clock at t0 and after capture, extraction, matching and policy;
    // the stage durations are the differences, so the readings are exact.
    let mut clock_ns = [t; 5];
    for (i, st) in [Stage::Capture, Stage::Extract, Stage::Match, Stage::Policy]
        .into_iter()
        .enumerate()
    {
        clock_ns[i + 1] = clock_ns[i] + s.record.stage_ns[st as usize];
    }
    let policy = schema::PolicyMsg {
        episode: ep,
        step,
        t0_ns: t,
        action: s
            .record
            .chosen
            .unwrap_or_else(|| out.greedy_action())
            .name()
            .into(),
        logits: out.logits,
        value: out.value,
        n_match: s.record.n_match,
        w_global: w.is_finite().then_some(w),
        outcome: outcome_name(s.outcome).into(),
        clock_ns: Some(clock_ns),
    };

    let ns = |st: Stage| s.record.stage_ns[st as usize];
    let lat = schema::LatencyMsg {
        episode: ep,
        step,
        capture_ns: ns(Stage::Capture),
        extract_ns: ns(Stage::Extract),
        match_ns: ns(Stage::Match),
        policy_ns: ns(Stage::Policy),
        command_ns: ns(Stage::Command),
        work_ns: ns(Stage::Work),
        jitter_ns: s.record.jitter_ns,
    };

    let cmd = schema::CommandMsg {
        episode: ep,
        step,
        action: s.record.action.map(|a: Action| a.name().to_string()),
    };

    let fb = schema::FeedbackMsg {
        episode: ep,
        step,
        distance_m: s.motion.distance_m,
        yaw_rad: s.motion.yaw_rad,
        collided: s.motion.collided,
        healthy: s.status.healthy,
        moving: s.status.moving,
        error_bits: s.status.error_bits,
    };
    StepMessages {
        policy,
        latency: lat,
        command: cmd,
        feedback: fb,
    }
}

/// The `/can/frames` message for `frames`.
pub(crate) fn can_message(
    ep: u32,
    step: Option<u32>,
    when: &str,
    overflow: u32,
    frames: &[CanRecord],
) -> serde_json::Value {
    let frames: Vec<serde_json::Value> = frames
        .iter()
        .map(|f| {
            let hex: String = f.data[..f.len as usize]
                .iter()
                .map(|b| format!("{b:02x}"))
                .collect();
            serde_json::json!({"t_ns": f.t_ns, "id": f.id, "rtr": f.rtr, "data": hex, "sender": f.sender})
        })
        .collect();
    serde_json::json!({"episode": ep, "step": step, "when": when, "overflow": overflow, "frames": frames})
}

/// Where the writer thread puts what the loop queued: the MCAP file ([`WriterState`]) or the
/// live server (`crate::live`). Called on the writer thread only.
pub(crate) trait Output: Send + 'static {
    const THREAD_NAME: &'static str;
    fn step(&mut self, s: &StepSlot);
    fn episode(&mut self, e: &EpisodeStart);
    fn episode_end(&mut self, t_ns: u64, r: &schema::EpisodeEndMsg);
    #[allow(clippy::too_many_arguments)]
    fn can(
        &mut self,
        seq: u32,
        t: u64,
        ep: u32,
        step: Option<u32>,
        when: &str,
        overflow: u32,
        frames: &[CanRecord],
    );
    fn flush(&mut self);
    /// Nothing queued right now (a live output republishes what late clients missed).
    fn idle(&mut self) {}
    fn finish(self, dropped: u64, can_dropped: u64) -> Result<RecordReport, RecordError>;
}

impl Output for WriterState {
    const THREAD_NAME: &'static str = "kprl-recorder";
    fn step(&mut self, s: &StepSlot) {
        WriterState::step(self, s)
    }
    fn episode(&mut self, e: &EpisodeStart) {
        WriterState::episode(self, e)
    }
    fn episode_end(&mut self, t_ns: u64, r: &schema::EpisodeEndMsg) {
        self.json(schema::EPISODE_RESULT, r.index, t_ns, r);
    }
    fn can(
        &mut self,
        seq: u32,
        t: u64,
        ep: u32,
        step: Option<u32>,
        when: &str,
        overflow: u32,
        frames: &[CanRecord],
    ) {
        WriterState::can(self, seq, t, ep, step, when, overflow, frames)
    }
    fn flush(&mut self) {
        WriterState::flush(self)
    }
    fn finish(self, dropped: u64, can_dropped: u64) -> Result<RecordReport, RecordError> {
        WriterState::finish(self, dropped, can_dropped)
    }
}

/// Lowers the calling thread's CPU priority by 5 nice levels (Linux): on a busy machine the
/// control loop, not the recorder, should get the core.
fn lower_thread_priority() {
    #[cfg(target_os = "linux")]
    // SAFETY: plain syscalls on the calling thread's own id; no memory is passed.
    unsafe {
        let tid = libc::gettid() as libc::id_t;
        *libc::__errno_location() = 0;
        let cur = libc::getpriority(libc::PRIO_PROCESS, tid);
        if *libc::__errno_location() == 0 {
            let _ = libc::setpriority(libc::PRIO_PROCESS, tid, (cur + 5).min(19));
        }
    }
}

/// The writer polls the queue instead of blocking on it: a blocked receiver would make every
/// `try_send` on the loop thread a futex wake-up (a syscall, and often a preemption of the
/// loop by the freshly woken writer). Polling keeps the loop side a lock-free push.
const POLL: Duration = Duration::from_millis(5);

fn writer_thread<O: Output>(
    mut st: O,
    rx: Receiver<Msg>,
    shared: Arc<Shared>,
    flush_every: Duration,
) -> Result<RecordReport, RecordError> {
    lower_thread_priority();
    let mut last_flush = std::time::Instant::now();
    loop {
        match rx.try_recv() {
            Ok(Msg::Step(slot)) => {
                st.step(&slot);
                shared
                    .pool
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .push(slot);
                shared.written.fetch_add(1, Ordering::Release);
            }
            Ok(Msg::Episode(e)) => st.episode(&e),
            Ok(Msg::EpisodeEnd(t, r)) => {
                st.episode_end(t, &r);
                // Episode boundaries are natural chunk boundaries.
                st.flush();
                last_flush = std::time::Instant::now();
            }
            Ok(Msg::Can {
                episode,
                step,
                when,
                frames,
            }) => {
                if let Some(first) = frames.first() {
                    st.can(0, first.t_ns, episode, step, when, 0, &frames);
                }
                st.idle();
            }
            Ok(Msg::Finish) | Err(TryRecvError::Disconnected) => break,
            Err(TryRecvError::Empty) => {
                st.idle();
                std::thread::sleep(POLL)
            }
        }
        if last_flush.elapsed() >= flush_every {
            st.flush();
            last_flush = std::time::Instant::now();
        }
    }
    let dropped = shared.dropped.load(Ordering::Relaxed);
    let can_dropped = shared.can_dropped.load(Ordering::Relaxed);
    st.finish(dropped, can_dropped)
}
