//! Channels, schemas and message bodies of a kprl recording.
//!
//! The image, annotation and pose channels carry the Foxglove SDK's own typed schemas
//! (`foxglove::schemas::{RawImage, ImageAnnotations, PoseInFrame}`): protobuf messages, with
//! the SDK's descriptor as the MCAP schema (`protobuf` encoding), so Foxglove's image and 3-D
//! panels show them and images are raw bytes (no base64). kprl's own messages (`kprl.*`) have
//! no Foxglove schema: they are `json` with the `jsonschema` schemas below.
//!
//! Files written before the SDK schemas (kprl 0.1.0 up to the change: every channel `json`,
//! images base64 in JSON) still read: [`crate::read`] decodes `/camera/image` and
//! `/goal/image` by the channel's message encoding.
//!
//! Every per-step message has the MCAP `sequence` of its step (a counter over the whole run,
//! from 0) and `log_time` = the step's capture time `t0` on the UNIX clock, so all channels of
//! one step line up in time and can be joined on `sequence`.

use foxglove::schemas::{ImageAnnotations, PoseInFrame, RawImage};
use foxglove::Encode;
use serde::{Deserialize, Serialize};
use std::borrow::Cow;

/// How a channel's messages are encoded.
#[derive(Clone, Copy, Debug)]
pub enum Body {
    /// kprl's own message: `json`, with this JSON Schema text (`jsonschema`).
    Json(&'static str),
    /// A Foxglove SDK schema: `protobuf`, with the SDK's descriptor (`T::get_schema`).
    Sdk(fn() -> Option<foxglove::Schema>),
}

/// One channel: topic, schema name and how its messages are encoded.
#[derive(Clone, Copy, Debug)]
pub struct ChannelDef {
    pub topic: &'static str,
    pub schema: &'static str,
    pub body: Body,
}

impl ChannelDef {
    const fn json(topic: &'static str, schema: &'static str, text: &'static str) -> Self {
        ChannelDef {
            topic,
            schema,
            body: Body::Json(text),
        }
    }
    const fn sdk<T: Encode>(topic: &'static str, schema: &'static str) -> Self {
        ChannelDef {
            topic,
            schema,
            body: Body::Sdk(T::get_schema),
        }
    }
    /// The MCAP message encoding (`json` or `protobuf`).
    pub fn message_encoding(&self) -> &'static str {
        match self.body {
            Body::Json(_) => "json",
            Body::Sdk(_) => "protobuf",
        }
    }
    /// The MCAP schema record: name, encoding (`jsonschema` or `protobuf`) and data (the
    /// JSON Schema text or the SDK's serialized `FileDescriptorSet`).
    pub fn mcap_schema(&self) -> (String, String, Cow<'static, [u8]>) {
        match self.body {
            Body::Json(text) => (
                self.schema.into(),
                "jsonschema".into(),
                Cow::Borrowed(text.as_bytes()),
            ),
            Body::Sdk(get) => {
                let s = get().expect("the SDK's schemas all have a schema");
                (s.name, s.encoding, s.data)
            }
        }
    }
}

const POLICY_STEP: &str = r#"{"title":"kprl.PolicyStep","type":"object","properties":{"episode":{"type":"integer"},"step":{"type":"integer"},"t0_ns":{"type":"integer","description":"capture time on the loop clock"},"action":{"type":"string","enum":["forward","left","right"],"description":"action the loop chose from the logits: greedy, or sampled with control.action_selection = sample (issued or not: see /base/command)"},"logits":{"type":"array","items":{"type":"number"},"minItems":3,"maxItems":3},"value":{"type":"number"},"n_match":{"type":"integer"},"w_global":{"type":["number","null"],"description":"fusion weight of the global branch"},"outcome":{"type":"string","enum":["moved","skipped","arrived"]},"clock_ns":{"type":["array","null"],"items":{"type":"integer"},"minItems":5,"maxItems":5,"description":"the loop clock's readings t0..t4 (capture start, capture end, extraction end, matching end, policy end): replay feeds them back so each step takes the same overrun decision"}}}"#;

const STAGE_LATENCY: &str = r#"{"title":"kprl.StageLatency","type":"object","description":"stage durations of one step, nanoseconds","properties":{"episode":{"type":"integer"},"step":{"type":"integer"},"capture_ns":{"type":"integer"},"extract_ns":{"type":"integer"},"match_ns":{"type":"integer"},"policy_ns":{"type":"integer"},"command_ns":{"type":"integer"},"work_ns":{"type":"integer","description":"t0..end of policy"},"jitter_ns":{"type":"integer","description":"command issue minus t0 + L"}}}"#;

const BASE_COMMAND: &str = r#"{"title":"kprl.BaseCommand","type":"object","properties":{"episode":{"type":"integer"},"step":{"type":"integer"},"action":{"type":["string","null"],"enum":["forward","left","right",null],"description":"command sent to the base; null when none was issued (skipped or arrived)"}}}"#;

const BASE_FEEDBACK: &str = r#"{"title":"kprl.BaseFeedback","type":"object","properties":{"episode":{"type":"integer"},"step":{"type":"integer"},"distance_m":{"type":"number"},"yaw_rad":{"type":"number"},"collided":{"type":"boolean"},"healthy":{"type":"boolean"},"moving":{"type":"boolean"},"error_bits":{"type":"integer"}}}"#;

const CAN_FRAMES: &str = r#"{"title":"kprl.CanFrames","type":"object","description":"raw CAN frames: those that completed on the wire during one step (--via-can), outside the steps (start-up, the faulting step and the stop at an episode's end, the final stop and IDLE), or a batch from the bus monitor (robot; step null)","properties":{"episode":{"type":"integer"},"step":{"type":["integer","null"]},"when":{"type":"string","enum":["start-up","step","episode-end","shutdown","monitor"],"description":"start-up: the drive start-up sequence; step: during step `step`; episode-end: after the episode's last completed step up to its stop (a faulting step's frames, the error heartbeat, the stop); shutdown: the drop guard's stop and IDLE; monitor: a batch read from the bus (robot)"},"overflow":{"type":"integer","description":"frames not recorded (slot full)"},"frames":{"type":"array","items":{"type":"object","properties":{"t_ns":{"type":"integer"},"id":{"type":"integer"},"rtr":{"type":"boolean"},"data":{"type":"string","description":"hex"},"sender":{"type":"string"}}}}}}"#;

const EPISODE: &str = r#"{"title":"kprl.Episode","type":"object","properties":{"index":{"type":"integer"},"sequence_start":{"type":"integer"},"info":{"type":"object","description":"backend-specific episode description (simulator: start and goal pose)"}}}"#;

const EPISODE_END: &str = r#"{"title":"kprl.EpisodeEnd","type":"object","properties":{"index":{"type":"integer"},"steps":{"type":"integer"},"arrived":{"type":"boolean"},"success":{"type":["boolean","null"]},"spl":{"type":["number","null"]},"fault":{"type":["string","null"]}}}"#;

pub const CAMERA_IMAGE: ChannelDef =
    ChannelDef::sdk::<RawImage>("/camera/image", "foxglove.RawImage");
pub const CAMERA_ANNOTATIONS: ChannelDef =
    ChannelDef::sdk::<ImageAnnotations>("/camera/annotations", "foxglove.ImageAnnotations");
pub const GOAL_IMAGE: ChannelDef = ChannelDef::sdk::<RawImage>("/goal/image", "foxglove.RawImage");
pub const GOAL_ANNOTATIONS: ChannelDef =
    ChannelDef::sdk::<ImageAnnotations>("/goal/annotations", "foxglove.ImageAnnotations");
pub const POLICY: ChannelDef = ChannelDef::json("/policy", "kprl.PolicyStep", POLICY_STEP);
pub const LATENCY: ChannelDef = ChannelDef::json("/latency", "kprl.StageLatency", STAGE_LATENCY);
pub const COMMAND: ChannelDef = ChannelDef::json("/base/command", "kprl.BaseCommand", BASE_COMMAND);
pub const FEEDBACK: ChannelDef =
    ChannelDef::json("/base/feedback", "kprl.BaseFeedback", BASE_FEEDBACK);
pub const SIM_POSE: ChannelDef =
    ChannelDef::sdk::<PoseInFrame>("/sim/pose", "foxglove.PoseInFrame");
pub const CAN: ChannelDef = ChannelDef::json("/can/frames", "kprl.CanFrames", CAN_FRAMES);
pub const EPISODE_START: ChannelDef = ChannelDef::json("/episode", "kprl.Episode", EPISODE);
pub const EPISODE_RESULT: ChannelDef =
    ChannelDef::json("/episode/end", "kprl.EpisodeEnd", EPISODE_END);

/// Every channel, in registration order.
pub const ALL_CHANNELS: [ChannelDef; 12] = [
    EPISODE_START,
    GOAL_IMAGE,
    GOAL_ANNOTATIONS,
    CAMERA_IMAGE,
    CAMERA_ANNOTATIONS,
    POLICY,
    LATENCY,
    COMMAND,
    FEEDBACK,
    SIM_POSE,
    CAN,
    EPISODE_RESULT,
];

/// Name of the metadata record written at the start (run description).
pub const METADATA_RUN: &str = "kprl.run";
/// Name of the metadata record written by a clean finish (counts and drops).
pub const METADATA_RESULT: &str = "kprl.recording";

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PolicyMsg {
    pub episode: u32,
    pub step: u32,
    pub t0_ns: u64,
    pub action: String,
    pub logits: [f32; 3],
    pub value: f32,
    pub n_match: usize,
    pub w_global: Option<f32>,
    pub outcome: String,
    /// The loop clock's readings t0..t4 of the step (capture start and end, extraction end,
    /// matching end, policy end), nanoseconds. Absent in files written before they were
    /// recorded.
    #[serde(default)]
    pub clock_ns: Option<[u64; 5]>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LatencyMsg {
    pub episode: u32,
    pub step: u32,
    pub capture_ns: u64,
    pub extract_ns: u64,
    pub match_ns: u64,
    pub policy_ns: u64,
    pub command_ns: u64,
    pub work_ns: u64,
    pub jitter_ns: i64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CommandMsg {
    pub episode: u32,
    pub step: u32,
    pub action: Option<String>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct FeedbackMsg {
    pub episode: u32,
    pub step: u32,
    pub distance_m: f64,
    pub yaw_rad: f64,
    pub collided: bool,
    pub healthy: bool,
    pub moving: bool,
    pub error_bits: u32,
}

/// One frame of a `/can/frames` message.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct CanFrameMsg {
    /// When the frame completed on the wire (bus clock = loop clock), nanoseconds.
    pub t_ns: u64,
    pub id: u16,
    pub rtr: bool,
    /// Payload as lowercase hex.
    pub data: String,
    pub sender: String,
}

impl CanFrameMsg {
    /// The payload bytes (`None` when `data` is not hex of at most 8 bytes).
    pub fn bytes(&self) -> Option<Vec<u8>> {
        let d = self.data.as_bytes();
        // from_str_radix alone would take a sign ("+f").
        if d.len() % 2 == 1 || d.len() > 16 || !d.iter().all(u8::is_ascii_hexdigit) {
            return None;
        }
        d.chunks(2)
            .map(|p| u8::from_str_radix(std::str::from_utf8(p).ok()?, 16).ok())
            .collect()
    }
}

/// A `/can/frames` message.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CanFramesMsg {
    pub episode: u32,
    pub step: Option<u32>,
    /// `start-up`, `step`, `episode-end`, `shutdown` or `monitor` (see the schema). Absent
    /// in files written before it was recorded.
    #[serde(default)]
    pub when: Option<String>,
    pub overflow: u32,
    pub frames: Vec<CanFrameMsg>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EpisodeMsg {
    pub index: u32,
    pub sequence_start: u32,
    pub info: serde_json::Value,
}

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct EpisodeEndMsg {
    pub index: u32,
    pub steps: u32,
    pub arrived: bool,
    pub success: Option<bool>,
    pub spl: Option<f64>,
    pub fault: Option<String>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schemas_parse_and_topics_are_unique() {
        let mut topics = std::collections::BTreeSet::new();
        for c in ALL_CHANNELS {
            let (name, encoding, data) = c.mcap_schema();
            assert_eq!(name, c.schema, "{}", c.topic);
            match c.body {
                Body::Json(_) => {
                    assert_eq!(encoding, "jsonschema");
                    let v: serde_json::Value = serde_json::from_slice(&data)
                        .unwrap_or_else(|e| panic!("{}: {e}", c.schema));
                    assert_eq!(v["title"], c.schema, "{}", c.topic);
                }
                Body::Sdk(_) => {
                    assert_eq!(encoding, "protobuf", "{}", c.topic);
                    assert!(c.schema.starts_with("foxglove.") && !data.is_empty());
                }
            }
            assert!(topics.insert(c.topic));
        }
    }

    #[test]
    fn can_frame_payloads_parse_only_from_hex_of_at_most_8_bytes() {
        let f = |data: &str| CanFrameMsg {
            t_ns: 0,
            id: 0x00D,
            rtr: false,
            data: data.into(),
            sender: "host".into(),
        };
        assert_eq!(f("").bytes(), Some(vec![]));
        assert_eq!(f("00ff7A").bytes(), Some(vec![0, 0xff, 0x7a]));
        assert_eq!(f("0102030405060708").bytes().map(|b| b.len()), Some(8));
        for bad in ["0", "+f", "0g", "010203040506070809"] {
            assert_eq!(f(bad).bytes(), None, "{bad:?}");
        }
    }
}
