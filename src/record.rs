//! `kprl-run --record`: what goes into the `kprl.run` metadata record, and the recording
//! line of the run summary. The recorder itself is the `kprl-recorder` crate (`recorder/`),
//! kept out of `runtime` so the core stays free of file formats; this module is the glue
//! between the binary's flags and config and that crate.

use anyhow::{Context as _, Result};
use recorder::{RecordReport, Recorder, RecorderConfig};
use runtime::config::Config;
use std::collections::BTreeMap;
use std::path::Path;

/// sha256 of a model file, or the builtin's name when the config names a builtin.
pub fn model_hash(spec: &str) -> Result<String> {
    if spec.starts_with("builtin:") {
        return Ok(format!("{spec} (built in, no file)"));
    }
    let bytes = std::fs::read(spec).with_context(|| format!("hashing model file {spec}"))?;
    Ok(format!("sha256:{}", models::weights::sha256_hex(&bytes)))
}

/// What a run is: enough to know whether a replay should reproduce it.
pub struct RunDescription<'a> {
    pub backend: &'a str,
    pub world: &'a str,
    pub seed: u64,
    pub extractor: &'a str,
    pub policy: &'a str,
    pub cfg: &'a Config,
}

pub fn run_metadata(d: &RunDescription<'_>) -> Result<BTreeMap<String, String>> {
    let mut m = BTreeMap::new();
    m.insert("kprl_version".into(), env!("CARGO_PKG_VERSION").into());
    m.insert(
        "command_line".into(),
        std::env::args().collect::<Vec<_>>().join(" "),
    );
    m.insert("backend".into(), d.backend.into());
    m.insert("world".into(), d.world.into());
    m.insert("seed".into(), d.seed.to_string());
    m.insert("extractor".into(), d.extractor.into());
    m.insert("policy".into(), d.policy.into());
    m.insert(
        "extractor_hash".into(),
        model_hash(&d.cfg.models.extractor)?,
    );
    m.insert("policy_hash".into(), model_hash(&d.cfg.models.policy)?);
    m.insert("config_toml".into(), d.cfg.to_toml());
    Ok(m)
}

/// Opens the recording with the binary's defaults.
pub fn open_recorder(
    path: &Path,
    width: u32,
    height: u32,
    sim_pose: bool,
    can: bool,
    meta: BTreeMap<String, String>,
    now_ns: u64,
) -> Result<Recorder> {
    let mut cfg = RecorderConfig::new(width, height);
    cfg.sim_pose = sim_pose;
    cfg.can_frames_per_step = if can { 1024 } else { 0 };
    let offset = recorder::unix_offset_ns(now_ns);
    let mut meta = meta;
    meta.insert("unix_offset_ns".into(), offset.to_string());
    meta.insert("width".into(), width.to_string());
    meta.insert("height".into(), height.to_string());
    Ok(Recorder::create(path, cfg, meta, offset)?)
}

/// The summary's recording section.
#[derive(Clone, Debug, serde::Serialize)]
pub struct RecordingSummary {
    pub path: String,
    pub steps_recorded: u64,
    pub steps_dropped: u64,
    pub messages: BTreeMap<String, u64>,
    pub bytes: u64,
    /// Set when writing failed (the run itself went on).
    pub error: Option<String>,
}

impl RecordingSummary {
    pub fn from_result(path: &Path, r: Result<RecordReport, recorder::RecordError>) -> Self {
        match r {
            Ok(r) => RecordingSummary {
                path: r.path.display().to_string(),
                steps_recorded: r.steps_recorded,
                steps_dropped: r.steps_dropped,
                messages: r.messages,
                bytes: r.bytes,
                error: None,
            },
            Err(e) => RecordingSummary {
                path: path.display().to_string(),
                steps_recorded: 0,
                steps_dropped: 0,
                messages: BTreeMap::new(),
                bytes: 0,
                error: Some(e.to_string()),
            },
        }
    }

    pub fn line(&self) -> String {
        match &self.error {
            Some(e) => format!("recording  FAILED: {e}\n"),
            None => format!(
                "recording  {}: {} steps, {} dropped (queue full), {} messages, {:.1} MB\n",
                self.path,
                self.steps_recorded,
                self.steps_dropped,
                self.messages.values().sum::<u64>(),
                self.bytes as f64 / 1e6
            ),
        }
    }
}

/// Records every step as it is (no ground truth, no CAN log): the robot backend's observer.
pub struct RecordSteps<'a>(pub &'a mut Recorder);

impl runtime::control::StepObserver for RecordSteps<'_> {
    fn after_step(&mut self, view: &runtime::control::StepView<'_>) {
        self.0.record_step(view, None, |_| {});
    }
}
