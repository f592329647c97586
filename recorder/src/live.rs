//! `kprl-run --live`: the run as a Foxglove WebSocket server (feature `live`).
//!
//! The loop side is the recorder's ([`Recorder`]): the same preallocated step slots, the same
//! bounded queue and the same `record_step`, which never blocks and never allocates; a step
//! that finds no free slot or a full queue is dropped and counted ([`Recorder::dropped`],
//! reported in the run summary). Only the output differs: instead of the MCAP writer, the
//! thread behind the queue (`kprl-live`) publishes each step on the Foxglove SDK's channels,
//! and the SDK's server (on its own one-worker tokio runtime) sends them to the clients.
//!
//! Two drop points, both off the control thread:
//! - kprl's queue (`queue_len` steps): full when the publisher thread falls behind the loop;
//!   counted per step.
//! - the SDK's per-client backlog ([`LiveConfig::client_backlog`] messages): a client that
//!   reads slower than the run loses its oldest messages (not counted: the SDK reports it only
//!   as a `tracing` event; the other clients and the loop are not affected).
//!
//! Channels and schemas are the file's (`crate::schema`), message for message: the images,
//! annotations and the simulator's pose are the SDK's own typed schemas
//! (`foxglove.RawImage`, `foxglove.ImageAnnotations`, `foxglove.PoseInFrame`, protobuf, built
//! by the same `crate::sdk` functions); kprl's own messages (`/policy`, `/latency`,
//! `/base/*`, `/can/frames`, `/episode*`) are JSON, byte for byte what the recorder writes.

use crate::schema::{self, Body, ChannelDef};
use crate::sdk;
use crate::writer::{CanRecord, EpisodeStart, Output, StepSlot};
use crate::{RecordError, RecordReport, Recorder, RecorderConfig};
use foxglove::schemas::{ImageAnnotations, PoseInFrame, RawImage};
use foxglove::websocket::{ChannelView, Client, ServerListener};
use foxglove::{Channel, Context, RawChannel, Schema, WebSocketServer, WebSocketServerHandle};
use serde::Serialize;
use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Live server settings.
#[derive(Clone, Debug)]
pub struct LiveConfig {
    /// Address to listen on (port 0: any free port; [`LiveServer::addr`] says which).
    pub addr: SocketAddr,
    /// Messages the SDK buffers per client before it drops that client's oldest.
    pub client_backlog: usize,
    /// How often the goal image is sent again, for clients that connected after it.
    pub goal_every: Duration,
}

impl LiveConfig {
    pub fn new(addr: SocketAddr) -> Self {
        LiveConfig {
            addr,
            client_backlog: 256,
            goal_every: Duration::from_secs(1),
        }
    }
}

/// Counts subscriptions (to wait for a viewer before the robot moves).
#[derive(Default)]
struct Subscriptions {
    count: AtomicU64,
    clients: AtomicU64,
}

impl ServerListener for Subscriptions {
    fn on_subscribe(&self, _client: Client, _channel: ChannelView) {
        self.count.fetch_add(1, Ordering::Relaxed);
    }
    fn on_client_connect(&self) {
        self.clients.fetch_add(1, Ordering::Relaxed);
    }
}

/// What the run keeps of the live server besides the [`Recorder`] that feeds it.
pub struct LiveServer {
    addr: SocketAddr,
    subs: Arc<Subscriptions>,
}

impl LiveServer {
    /// The address the server listens on (the real port when 0 was asked for).
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }
    /// The `ws://` URL to open in Foxglove.
    pub fn url(&self) -> String {
        format!("ws://{}", self.addr)
    }
    /// Clients that have connected so far.
    pub fn clients_seen(&self) -> u64 {
        self.subs.clients.load(Ordering::Relaxed)
    }
    /// Waits until a client subscribed to at least `n` channels, or `timeout`; true if it did.
    pub fn wait_for_subscriptions(&self, n: u64, timeout: Duration) -> bool {
        let until = Instant::now() + timeout;
        while self.subs.count.load(Ordering::Relaxed) < n {
            if Instant::now() >= until {
                return false;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        true
    }
}

/// The publisher behind the queue.
struct LiveOutput {
    _ctx: Arc<Context>,
    handle: Option<WebSocketServerHandle>,
    /// Kept alive for the server's tasks; shut down after the server stopped.
    runtime: Option<tokio::runtime::Runtime>,
    camera: Channel<RawImage>,
    camera_ann: Channel<ImageAnnotations>,
    goal: Channel<RawImage>,
    goal_ann: Channel<ImageAnnotations>,
    /// `/sim/pose` (simulator only).
    pose: Option<Channel<PoseInFrame>>,
    json: BTreeMap<&'static str, Arc<RawChannel>>,
    unix_offset_ns: u64,
    buf: Vec<u8>,
    counts: BTreeMap<String, u64>,
    steps: u64,
    /// The current goal image and its keypoints, sent again every `goal_every`.
    last_goal: Option<(RawImage, Option<ImageAnnotations>)>,
    goal_sent: Instant,
    goal_every: Duration,
    url: String,
}

/// kprl's own channels (JSON, the recorder's schemas).
const JSON_CHANNELS: [ChannelDef; 7] = [
    schema::POLICY,
    schema::LATENCY,
    schema::COMMAND,
    schema::FEEDBACK,
    schema::CAN,
    schema::EPISODE_START,
    schema::EPISODE_RESULT,
];

impl LiveOutput {
    fn count(&mut self, topic: &str) {
        *self.counts.entry(topic.to_string()).or_insert(0) += 1;
    }

    fn json<T: Serialize>(&mut self, c: ChannelDef, t_ns: u64, msg: &T) {
        let Some(ch) = self.json.get(c.topic) else {
            return;
        };
        if !ch.has_sinks() {
            return;
        }
        self.buf.clear();
        if serde_json::to_writer(&mut self.buf, msg).is_err() {
            return;
        }
        ch.log_with_meta(
            &self.buf,
            foxglove::PartialMetadata::with_log_time(t_ns + self.unix_offset_ns),
        );
        self.count(c.topic);
    }

    fn send_goal(&mut self) {
        let Some((img, ann)) = &self.last_goal else {
            return;
        };
        if self.goal.has_sinks() {
            self.goal.log_with_time(img, self.unix_now());
            *self
                .counts
                .entry(schema::GOAL_IMAGE.topic.into())
                .or_insert(0) += 1;
        }
        if let Some(ann) = ann {
            if self.goal_ann.has_sinks() {
                self.goal_ann.log_with_time(ann, self.unix_now());
                *self
                    .counts
                    .entry(schema::GOAL_ANNOTATIONS.topic.into())
                    .or_insert(0) += 1;
            }
        }
        self.goal_sent = Instant::now();
    }

    fn unix_now(&self) -> u64 {
        crate::unix_offset_ns(0)
    }
}

impl Output for LiveOutput {
    const THREAD_NAME: &'static str = "kprl-live";

    fn step(&mut self, s: &StepSlot) {
        let t = s.record.t0.as_nanos();
        let unix = t + self.unix_offset_ns;
        let (ep, step) = (s.episode, s.record.step);
        if self.camera.has_sinks() {
            let img = sdk::image(&s.frame, "camera", unix);
            self.camera.log_with_time(&img, unix);
            self.count(schema::CAMERA_IMAGE.topic);
        }
        if step == 0 {
            let ann = sdk::goal_annotations(s, unix);
            if let Some(g) = self.last_goal.as_mut() {
                g.1 = Some(ann);
            }
            self.send_goal();
        }
        if self.camera_ann.has_sinks() {
            let ann = sdk::camera_annotations(s, unix);
            self.camera_ann.log_with_time(&ann, unix);
            self.count(schema::CAMERA_ANNOTATIONS.topic);
        }
        let m = crate::writer::step_messages(s);
        self.json(schema::POLICY, t, &m.policy);
        self.json(schema::LATENCY, t, &m.latency);
        self.json(schema::COMMAND, t, &m.command);
        self.json(schema::FEEDBACK, t, &m.feedback);
        if let (Some(p), Some(ch)) = (s.pose, &self.pose) {
            if ch.has_sinks() {
                ch.log_with_time(&sdk::pose(p, unix), unix);
                self.count(schema::SIM_POSE.topic);
            }
        }
        if s.can.capacity() > 0 {
            self.can(
                s.sequence,
                t,
                ep,
                Some(step),
                "step",
                s.can_overflow,
                &s.can,
            );
        }
        self.steps += 1;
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
        self.json(schema::EPISODE_START, e.t_ns, &msg);
        let img = sdk::image(&e.goal, "goal", e.t_ns + self.unix_offset_ns);
        self.last_goal = Some((img, None));
        self.send_goal();
    }

    fn episode_end(&mut self, t_ns: u64, r: &schema::EpisodeEndMsg) {
        self.json(schema::EPISODE_RESULT, t_ns, r);
    }

    fn can(
        &mut self,
        _seq: u32,
        t: u64,
        ep: u32,
        step: Option<u32>,
        when: &str,
        overflow: u32,
        frames: &[CanRecord],
    ) {
        let msg = crate::writer::can_message(ep, step, when, overflow, frames);
        self.json(schema::CAN, t, &msg);
    }

    fn flush(&mut self) {}

    fn idle(&mut self) {
        if self.goal_sent.elapsed() >= self.goal_every {
            self.send_goal();
        }
    }

    fn finish(mut self, dropped: u64, _can_dropped: u64) -> Result<RecordReport, RecordError> {
        // Let the clients take what is in their backlogs, then close the connections.
        if let Some(h) = self.handle.take() {
            std::thread::sleep(Duration::from_millis(200));
            h.stop().wait_blocking();
        }
        if let Some(rt) = self.runtime.take() {
            rt.shutdown_timeout(Duration::from_secs(1));
        }
        Ok(RecordReport {
            path: PathBuf::from(&self.url),
            steps_recorded: self.steps,
            steps_dropped: dropped,
            messages: std::mem::take(&mut self.counts),
            bytes: 0,
        })
    }
}

impl Recorder {
    /// Starts a Foxglove WebSocket server on `live.addr` and returns the loop-side handle
    /// that feeds it (the same API as a file recorder) and the server's address.
    pub fn live(
        cfg: RecorderConfig,
        live: LiveConfig,
        unix_offset_ns: u64,
    ) -> Result<(Recorder, LiveServer), RecordError> {
        let err = |detail: String| RecordError::Live {
            addr: live.addr.to_string(),
            detail,
        };
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("kprl-live-net")
            .enable_all()
            .build()
            .map_err(|e| err(format!("starting the server's runtime: {e}")))?;
        let ctx = Context::new();
        let subs = Arc::new(Subscriptions::default());
        let handle = WebSocketServer::new()
            .name(format!("kprl-run {}", env!("CARGO_PKG_VERSION")))
            .bind(live.addr.ip().to_string(), live.addr.port())
            .message_backlog_size(live.client_backlog)
            .listener(subs.clone())
            .context(&ctx)
            .tokio_runtime(runtime.handle())
            .start_blocking()
            .map_err(|e| {
                err(format!(
                    "cannot listen: {e} (is another kprl-run or foxglove_bridge on that port? \
                     pick another with --live HOST:PORT, or port 0 for any free one)"
                ))
            })?;
        let addr = SocketAddr::new(live.addr.ip(), handle.port());
        let mut json = BTreeMap::new();
        for c in JSON_CHANNELS {
            if c.topic == schema::CAN.topic && cfg.can_frames_per_step == 0 && !cfg.can_monitor {
                continue;
            }
            let Body::Json(text) = c.body else {
                unreachable!("{}: kprl's own channels are JSON", c.topic)
            };
            let ch = ctx
                .channel_builder(c.topic)
                .message_encoding("json")
                .schema(Schema::new(
                    c.schema,
                    "jsonschema",
                    text.as_bytes().to_vec(),
                ))
                .build_raw()
                .map_err(|e| err(format!("{}: {e}", c.topic)))?;
            json.insert(c.topic, ch);
        }
        let out = LiveOutput {
            camera: ctx.channel_builder(schema::CAMERA_IMAGE.topic).build(),
            camera_ann: ctx
                .channel_builder(schema::CAMERA_ANNOTATIONS.topic)
                .build(),
            goal: ctx.channel_builder(schema::GOAL_IMAGE.topic).build(),
            goal_ann: ctx.channel_builder(schema::GOAL_ANNOTATIONS.topic).build(),
            pose: cfg
                .sim_pose
                .then(|| ctx.channel_builder(schema::SIM_POSE.topic).build()),
            _ctx: ctx,
            handle: Some(handle),
            runtime: Some(runtime),
            json,
            unix_offset_ns,
            buf: Vec::with_capacity(1 << 12),
            counts: BTreeMap::new(),
            steps: 0,
            last_goal: None,
            goal_sent: Instant::now(),
            goal_every: live.goal_every,
            url: format!("ws://{addr}"),
        };
        let rec = Recorder::spawn(
            out,
            &cfg,
            std::path::Path::new(&format!("ws://{addr}")),
            unix_offset_ns,
        )?;
        Ok((rec, LiveServer { addr, subs }))
    }
}
