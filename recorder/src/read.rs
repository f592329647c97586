//! Reading a recording back for replay: the run metadata, every episode's goal image and
//! the recorded frames and policy outputs, joined on the MCAP `sequence`.
//!
//! A file whose writer was killed has no summary or footer; it is read linearly up to the
//! first incomplete record, and [`Recording::truncated`] says so.
//!
//! Images are decoded by their channel's message encoding: `protobuf` (the Foxglove SDK's
//! `foxglove.RawImage`, what the recorder writes), or `json` (the same schema as JSON with
//! base64 data, what it wrote before the SDK schemas), so older files replay too.

use crate::schema::{self, CanFramesMsg, EpisodeEndMsg, EpisodeMsg, PolicyMsg};
use crate::ReadError;
use foxglove::schemas::RawImage;
// `Decode` is the SDK's (hidden) counterpart of `Encode` for its own schemas (prost).
use foxglove::Decode;
use runtime::msg::{Frame, Instant};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// One recorded step: the frame the loop saw and what the policy decided.
#[derive(Clone, Debug)]
pub struct RecordedStep {
    pub sequence: u32,
    pub frame: Frame,
    pub policy: PolicyMsg,
}

#[derive(Clone, Debug)]
pub struct RecordedEpisode {
    pub index: u32,
    pub goal: Frame,
    pub info: serde_json::Value,
    /// Steps in recorded order (a dropped step leaves a gap in `policy.step`).
    pub steps: Vec<RecordedStep>,
    pub end: Option<EpisodeEndMsg>,
}

#[derive(Clone, Debug)]
pub struct Recording {
    pub path: PathBuf,
    /// The `kprl.run` metadata record (config, model hashes, version, seed...).
    pub run: BTreeMap<String, String>,
    /// The `kprl.recording` metadata (only in a cleanly finished file).
    pub result: Option<BTreeMap<String, String>>,
    pub episodes: Vec<RecordedEpisode>,
    /// Messages per topic.
    pub counts: BTreeMap<String, u64>,
    /// Every `/can/frames` message in file order (per step, and the batches outside the
    /// steps: start-up, episode end, shutdown, monitor).
    pub can: Vec<CanFramesMsg>,
    /// Why reading stopped early (a killed run: no footer, torn last chunk).
    pub truncated: Option<String>,
}

/// Decodes a `foxglove.RawImage` of `topic` (protobuf, or JSON in older files) into a frame.
fn frame_of(path: &Path, topic: &str, encoding: &str, body: &[u8]) -> Result<Frame, ReadError> {
    let bad = |detail: String| ReadError::Corrupt {
        path: path.to_path_buf(),
        detail: format!("{topic}: {detail}"),
    };
    let m = match encoding {
        "protobuf" => RawImage::decode(body).map_err(|e| bad(format!("protobuf: {e}")))?,
        // Files written before the SDK schemas: the SDK's serde form is the same JSON (bytes
        // as base64).
        "json" => serde_json::from_slice(body).map_err(|e| bad(e.to_string()))?,
        other => {
            return Err(bad(format!(
                "message encoding {other:?}, expected \"protobuf\" (or \"json\" in older files)"
            )))
        }
    };
    if m.encoding != "rgb8" {
        return Err(bad(format!(
            "image encoding {:?}, expected \"rgb8\"",
            m.encoding
        )));
    }
    let need = m.width as usize * m.height as usize * 3;
    if m.data.len() != need || m.step != m.width * 3 {
        return Err(bad(format!(
            "{}x{} rgb8 image with {} bytes (step {}), expected {need}",
            m.width,
            m.height,
            m.data.len(),
            m.step
        )));
    }
    let mut f = Frame::new(m.width, m.height);
    f.rgb.copy_from_slice(&m.data);
    f.t_capture = Instant(m.timestamp.map_or(0, |t| t.total_nanos()));
    Ok(f)
}

impl Recording {
    /// Reads `path`. Errors name the file and say what to do; a truncated file is not an
    /// error (see [`Recording::truncated`]) as long as its first chunk is complete.
    pub fn open(path: &Path) -> Result<Recording, ReadError> {
        let bytes = std::fs::read(path).map_err(|e| ReadError::Open {
            path: path.to_path_buf(),
            source: e,
        })?;
        Self::from_bytes(path, &bytes)
    }

    pub fn from_bytes(path: &Path, bytes: &[u8]) -> Result<Recording, ReadError> {
        let corrupt = |detail: String| ReadError::Corrupt {
            path: path.to_path_buf(),
            detail,
        };
        if bytes.len() < 8 || &bytes[..8] != mcap::MAGIC {
            return Err(ReadError::NotMcap {
                path: path.to_path_buf(),
            });
        }
        let mut truncated = None;
        // Metadata records sit between chunks, at the top level.
        let mut run = None;
        let mut result = None;
        match mcap::read::LinearReader::new(bytes) {
            Ok(reader) => {
                for rec in reader {
                    match rec {
                        Ok(mcap::records::Record::Metadata(m))
                            if m.name == schema::METADATA_RUN =>
                        {
                            run = Some(m.metadata)
                        }
                        Ok(mcap::records::Record::Metadata(m))
                            if m.name == schema::METADATA_RESULT =>
                        {
                            result = Some(m.metadata)
                        }
                        Ok(_) => {}
                        Err(e) => {
                            truncated = Some(e.to_string());
                            break;
                        }
                    }
                }
            }
            Err(e) => return Err(corrupt(e.to_string())),
        }
        let run = run.ok_or_else(|| {
            corrupt(format!(
                "no {:?} metadata record: not a kprl recording (record one with kprl-run --record)",
                schema::METADATA_RUN
            ))
        })?;

        let mut episodes: Vec<RecordedEpisode> = Vec::new();
        let mut counts = BTreeMap::new();
        // Frames and policy messages of a step, joined on sequence.
        let mut frames: BTreeMap<u32, Frame> = BTreeMap::new();
        let mut policies: BTreeMap<u32, PolicyMsg> = BTreeMap::new();
        let mut pending_goal: Option<Frame> = None;
        let mut can: Vec<CanFramesMsg> = Vec::new();
        let stream = mcap::MessageStream::new(bytes).map_err(|e| corrupt(e.to_string()))?;
        for msg in stream {
            let msg = match msg {
                Ok(m) => m,
                Err(e) => {
                    if truncated.is_none() {
                        truncated = Some(e.to_string());
                    }
                    break;
                }
            };
            let topic = msg.channel.topic.as_str();
            *counts.entry(topic.to_string()).or_insert(0) += 1;
            let parse_err = |e: serde_json::Error| corrupt(format!("{topic}: {e}"));
            match topic {
                t if t == schema::EPISODE_START.topic => {
                    let e: EpisodeMsg = serde_json::from_slice(&msg.data).map_err(parse_err)?;
                    flush_steps(&mut episodes, &mut frames, &mut policies);
                    episodes.push(RecordedEpisode {
                        index: e.index,
                        goal: Frame::new(0, 0),
                        info: e.info,
                        steps: Vec::new(),
                        end: None,
                    });
                }
                t if t == schema::GOAL_IMAGE.topic => {
                    let enc = &msg.channel.message_encoding;
                    pending_goal = Some(frame_of(path, topic, enc, &msg.data)?);
                }
                t if t == schema::CAMERA_IMAGE.topic => {
                    let enc = &msg.channel.message_encoding;
                    frames.insert(msg.sequence, frame_of(path, topic, enc, &msg.data)?);
                }
                t if t == schema::POLICY.topic => {
                    let p: PolicyMsg = serde_json::from_slice(&msg.data).map_err(parse_err)?;
                    policies.insert(msg.sequence, p);
                }
                t if t == schema::CAN.topic => {
                    can.push(serde_json::from_slice(&msg.data).map_err(parse_err)?);
                }
                t if t == schema::EPISODE_RESULT.topic => {
                    let r: EpisodeEndMsg = serde_json::from_slice(&msg.data).map_err(parse_err)?;
                    flush_steps(&mut episodes, &mut frames, &mut policies);
                    if let Some(ep) = episodes.last_mut() {
                        ep.end = Some(r);
                    }
                }
                _ => {}
            }
            if let (Some(g), Some(ep)) = (pending_goal.take(), episodes.last_mut()) {
                ep.goal = g;
            }
        }
        flush_steps(&mut episodes, &mut frames, &mut policies);
        if episodes.is_empty() {
            return Err(corrupt(match &truncated {
                Some(t) => format!(
                    "no complete episode start in the file (the run was probably killed before \
                     its first chunk was flushed: {t})"
                ),
                None => "the recording has no episodes".into(),
            }));
        }
        Ok(Recording {
            path: path.to_path_buf(),
            run,
            result,
            episodes,
            counts,
            can,
            truncated,
        })
    }

    pub fn total_steps(&self) -> usize {
        self.episodes.iter().map(|e| e.steps.len()).sum()
    }
}

/// Moves the steps that have both a frame and a policy message into the last episode.
fn flush_steps(
    episodes: &mut [RecordedEpisode],
    frames: &mut BTreeMap<u32, Frame>,
    policies: &mut BTreeMap<u32, PolicyMsg>,
) {
    let Some(ep) = episodes.last_mut() else {
        frames.clear();
        policies.clear();
        return;
    };
    for (seq, policy) in std::mem::take(policies) {
        if let Some(frame) = frames.remove(&seq) {
            ep.steps.push(RecordedStep {
                sequence: seq,
                frame,
                policy,
            });
        }
    }
    frames.clear();
}

#[cfg(test)]
mod tests {
    use super::*;
    use foxglove::Encode;

    #[test]
    fn images_decode_from_sdk_protobuf_and_from_the_older_json() {
        let path = Path::new("t.mcap");
        let mut src = Frame::new(2, 1);
        src.rgb.copy_from_slice(&[0, 1, 2, 3, 4, 5]);
        let mut body = Vec::new();
        crate::sdk::image(&src, "camera", 1_000_000_002)
            .encode(&mut body)
            .unwrap();
        let f = frame_of(path, "/camera/image", "protobuf", &body).unwrap();
        assert_eq!((f.width, f.height, &f.rgb[..]), (2, 1, &src.rgb[..]));
        assert_eq!(f.t_capture, Instant(1_000_000_002));

        // What the recorder wrote before the SDK schemas (base64 by hand).
        let old = br#"{"timestamp":{"sec":1,"nsec":2},"frame_id":"camera","width":2,"height":1,"encoding":"rgb8","step":6,"data":"AAECAwQF"}"#;
        let f = frame_of(path, "/camera/image", "json", old).unwrap();
        assert_eq!((f.width, f.height, &f.rgb[..]), (2, 1, &src.rgb[..]));
        assert_eq!(f.t_capture, Instant(1_000_000_002));

        assert!(frame_of(path, "/camera/image", "cdr", &body).is_err());
        assert!(frame_of(path, "/camera/image", "protobuf", &body[..body.len() - 1]).is_err());
        let short = br#"{"timestamp":{"sec":1,"nsec":2},"frame_id":"camera","width":2,"height":1,"encoding":"rgb8","step":6,"data":"AAEC"}"#;
        assert!(frame_of(path, "/camera/image", "json", short).is_err());
    }
}
