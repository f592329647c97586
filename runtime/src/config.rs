//! Robot configuration: one TOML file, parsed with serde and validated.
//!
//! Unknown keys are rejected (serde `deny_unknown_fields`), and every number is checked
//! against an allowed range; errors name the key (`control.latency_ms`) and the range, so
//! a user can fix the file without reading code. Every key has a default, so an empty file
//! (or no file) is a valid configuration for the simulator.

use serde::{Deserialize, Serialize};
use std::fmt::Write as _;
use std::path::Path;

/// What to do when perception + policy finish after the command deadline `t0 + L`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OverrunPolicy {
    /// Stop the base and end the run with a fault (exit code 4).
    Stop,
    /// Do not issue this step's command; count it and go on with a fresh frame.
    Skip,
}

pub use crate::policy::ActionSelection;
use crate::scan_memory::OpenGate;

/// How a robot decides on its own that it has arrived (`control.arrival`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ArrivalRule {
    /// `n_match >= control.arrival_min_matches` (the published deployed variant: 15 at 48
    /// keypoints).
    MatchCount,
    /// `control.arrival_logistic`: P(arrived | n_match, cos_dist) >= p_min, fitted offline by
    /// `kprl-train arrival` on training scenes (the default; `docs/arrival.md`).
    Logistic,
}

/// The matcher's rule (`control.match_rule`); see [`crate::features::MatchRule`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MatchRuleKind {
    /// XFeat's own: mutual nearest neighbour with cosine similarity above
    /// `control.match_min_cosine`.
    Cosine,
    /// Mutual nearest neighbour with Lowe's ratio test at `control.match_ratio`.
    Ratio,
}

/// ODrive CAN Simple firmware generation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum OdriveProtocol {
    #[serde(rename = "odrive-v0.6")]
    V06,
    #[serde(rename = "odrive-v0.5")]
    V05,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub robot: RobotConfig,
    pub camera: CameraConfig,
    pub can: CanConfig,
    pub models: ModelsConfig,
    pub control: ControlConfig,
}

/// Geometry of the differential-drive base.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobotConfig {
    /// Wheel radius in metres.
    pub wheel_radius_m: f64,
    /// Distance between the two wheel contact points in metres.
    pub track_width_m: f64,
    /// Wheel surface speed limit in m/s (the action profiles never exceed it).
    pub max_wheel_speed_mps: f64,
    /// Robot footprint radius in metres (the simulator's agent radius is 0.1 m).
    pub radius_m: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    /// V4L2 device path (robot backend only).
    pub device: String,
    /// Capture size requested from the device; frames are resized to the model input.
    pub width: i64,
    pub height: i64,
    pub fps: i64,
    /// A frame older than this (or no frame at all) is a camera fault: the base is stopped.
    pub timeout_ms: i64,
    /// Horizontal field of view in degrees (the method was trained at 90).
    pub hfov_deg: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CanConfig {
    pub protocol: OdriveProtocol,
    /// ODrive node id of the left and right wheel axes (0..=63).
    pub left_node_id: i64,
    pub right_node_id: i64,
    /// Right wheel spins the other way for forward motion on most bases.
    pub right_inverted: bool,
    /// Rate at which velocity setpoints are streamed during a motion.
    pub command_rate_hz: i64,
    /// No heartbeat from a node for this long is a drive fault.
    pub heartbeat_timeout_ms: i64,
    /// Drive-side watchdog written to both drives at start-up (v0.6, RxSdo) and read back
    /// before they are armed: the drive disarms itself if kprl goes silent (killed, hung).
    pub drive_watchdog_ms: i64,
    /// v0.6: the drives' firmware version (`major.minor.revision`, e.g. "0.6.10") that the
    /// two endpoint ids below belong to; start-up refuses drives reporting another version.
    /// Empty: not configured (a robot then refuses to start; the simulator uses its own).
    pub firmware_version: String,
    /// v0.6: the drives' board as Get_Version reports it (`hw_major.hw_minor.hw_variant`,
    /// e.g. "5.2.0" for an ODrive S1): start-up refuses drives reporting another board.
    /// With `firmware_version` and without the endpoint ids below, the ids come from kprl's
    /// table of known builds (`drivers::odrive::endpoints`). Empty: not checked.
    pub hardware_version: String,
    /// v0.6: endpoint id of `axis0.config.watchdog_timeout` in that firmware's
    /// `flat_endpoints.json`; -1: not configured.
    pub watchdog_timeout_endpoint: i64,
    /// v0.6: endpoint id of `axis0.config.enable_watchdog`; -1: not configured.
    pub enable_watchdog_endpoint: i64,
    /// v0.5 only: CAN Simple v0.5 cannot write settings, so the drives' watchdog must have
    /// been configured over USB (odrivetool) beforehand. Setting this to true is the
    /// operator's acknowledgement that it was; without it a v0.5 robot does not start.
    pub watchdog_preconfigured: bool,
    /// Stopping brakes: zero velocity first, IDLE (which disarms, so the wheel would coast)
    /// once the encoder estimates say both wheels stopped, at the latest after this.
    pub stop_settle_ms: i64,
    /// The loop-stall guard thread sends the stop when the loop has not called the drive
    /// base for this long while the wheels are commanded to move.
    pub stall_guard_ms: i64,
    /// On bus-off, take the CAN link down and up before sending the stop, so setpoints the
    /// kernel queued before the fault are dropped instead of going out ahead of it. Needs
    /// `CAP_NET_ADMIN` (deploy/kprl.service grants it); without it kprl-run warns at start.
    pub flush_link_on_bus_off: bool,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelsConfig {
    /// Extractor: `xfeat` (default) / `xfeat-int8` (the XFeat files generated in
    /// `models/generated/`), a path to an ONNX file meeting the extractor contract, or
    /// `builtin:patch` (the placeholder patch extractor).
    pub extractor: String,
    /// Policy: `keypointrl` (default) / `keypointrl-int8` (the trained policy shipped in
    /// `models/policy/`), a path to an ONNX policy file, or `builtin:servo` /
    /// `builtin:scan-servo` / `builtin:scan-template` / `builtin:scan-memory` (placeholders).
    pub policy: String,
    /// Model input size; camera frames are resized to it.
    pub input_width: i64,
    pub input_height: i64,
    /// Detection scale of an ONNX extractor: its file takes `extractor_upsample` times
    /// `input_width x input_height` and frames are upsampled bilinearly before inference
    /// (`runtime::onnx_extractor::OnnxExtractorConfig::upsample`). 1: the file takes the
    /// frame size. 2 with a 320x240 file (`kprl-models build-xfeat --width 320 --height
    /// 240`) meets issue 4's reprojection criterion, for about 4x the extraction time.
    pub extractor_upsample: i64,
    /// Keypoints an ONNX extractor keeps per image, K (1 ..= 256): also the most matches,
    /// the policy's match rows and the fusion weight's n_max. Unset: what the ONNX policy
    /// was trained with (its `kprl.keypoints`), else
    /// [`crate::features::DEFAULT_KEYPOINTS`]. Set and different from the policy's: refused.
    pub keypoints: Option<i64>,
    /// Append the frame's 512-bin colour histogram to an ONNX extractor's global
    /// descriptor (`runtime::features::colour_histogram_into`). A policy runs with the
    /// value it was trained with (a training recipe's `colour_histogram`, metadata
    /// `kprl.colour_histogram`).
    pub colour_histogram: bool,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControlConfig {
    /// Latency budget L: the command is issued at exactly t0 + L after the frame capture t0.
    pub latency_ms: f64,
    /// How long before the deadline the loop stops sleeping and spins (OS wake-up slack).
    pub spin_us: i64,
    pub overrun_policy: OverrunPolicy,
    /// Step limit per episode.
    pub max_steps: i64,
    /// How often the loop polls the base while a motion runs.
    pub motion_poll_ms: f64,
    /// The matcher: `"cosine"` (XFeat's rule) or `"ratio"`. Unset: what the ONNX policy
    /// was trained with (`kprl.match_rule`), else `"cosine"`. Like the two thresholds below,
    /// a value set here that differs from the policy's is refused at start-up.
    pub match_rule: Option<MatchRuleKind>,
    /// `match_rule = "cosine"`: keep a mutual nearest neighbour when its cosine similarity
    /// is above this. Unset: the policy's, else 0.82 (XFeat's `min_cossim`).
    pub match_min_cosine: Option<f64>,
    /// `match_rule = "ratio"`: Lowe ratio. Unset: the policy's, else 0.8.
    pub match_ratio: Option<f64>,
    /// The hand-written policies (`builtin:servo`, `builtin:scan-*`) servo on the matches
    /// when at least this many keypoints match, and search otherwise. Unset: 130 with the
    /// cosine matcher (chosen on the val episodes at K = 256, `docs/matching.md`), 3 with
    /// the ratio test, which keeps few wrong matches.
    pub servo_min_matches: Option<i64>,
    /// Self-decided arrival rule (no oracle on a robot).
    pub arrival: ArrivalRule,
    /// `arrival = "match-count"`: stop when this many keypoints match. Unset: the count
    /// fitted for the matcher (`control::MatchCountArrival::default_for`).
    pub arrival_min_matches: Option<i64>,
    /// `arrival = "logistic"`: the fitted detector (`kprl-train arrival` prints one). Unset:
    /// the fit for the matcher (`control::LogisticArrival::default_for`).
    pub arrival_logistic: Option<crate::arrival::LogisticArrival>,
    pub action_selection: ActionSelection,
    /// Seed of `action_selection = "sample"` (episode k uses a stream derived from seed, k).
    pub action_seed: i64,
    /// How the goal template search scores a window: `"learned"` (the default; what
    /// the shipped policy saw) or `"ncc"` (plain cross-correlation, what
    /// older policy files saw). A policy file with the template input records its own
    /// (`kprl.template_score`) and start-up refuses a mismatch.
    pub template_score: crate::template::TemplateScore,
    /// The scan memory heads for the best template view among those estimated at least
    /// this free ahead (metres, [`crate::open_space`]); 0 = off (what a policy file without `kprl.scan_gate` saw).
    /// The defaults of the three `scan_*` keys are what the shipped policy was trained with.
    /// A policy file with the memory input records its own (`kprl.scan_gate`) and
    /// start-up refuses a mismatch.
    pub scan_open_min_m: f64,
    /// The scan memory ends an advance when the view ahead is estimated less free than
    /// this (metres); 0 = off.
    pub scan_stop_min_m: f64,
    /// The scan memory lets an advance go on, up to this many forward steps, while the way
    /// ahead is estimated open and the goal template scores as well as when it set out;
    /// 0 = off ([`crate::scan_memory::OpenGate::extend_to`]).
    pub scan_extend_to: i64,
}

impl Default for RobotConfig {
    fn default() -> Self {
        RobotConfig {
            wheel_radius_m: 0.05,
            track_width_m: 0.30,
            max_wheel_speed_mps: 0.5,
            radius_m: 0.1,
        }
    }
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            device: "/dev/video0".into(),
            width: 640,
            height: 480,
            fps: 30,
            timeout_ms: 500,
            hfov_deg: 90.0,
        }
    }
}

impl Default for CanConfig {
    fn default() -> Self {
        CanConfig {
            protocol: OdriveProtocol::V06,
            left_node_id: 0,
            right_node_id: 1,
            right_inverted: true,
            command_rate_hz: 50,
            heartbeat_timeout_ms: 300,
            drive_watchdog_ms: 250,
            firmware_version: String::new(),
            hardware_version: String::new(),
            watchdog_timeout_endpoint: -1,
            enable_watchdog_endpoint: -1,
            watchdog_preconfigured: false,
            // See drivers::odrive::OdriveConfig::stop_settle_timeout for why 500 ms.
            stop_settle_ms: 500,
            // Well inside the 250 ms drive watchdog, and 5 motion polls / 5 command periods.
            stall_guard_ms: 100,
            flush_link_on_bus_off: true,
        }
    }
}

impl Default for ModelsConfig {
    fn default() -> Self {
        ModelsConfig {
            extractor: "xfeat".into(),
            policy: "keypointrl".into(),
            input_width: 160,
            input_height: 120,
            extractor_upsample: 1,
            keypoints: None,
            colour_histogram: false,
        }
    }
}

impl Default for ControlConfig {
    fn default() -> Self {
        ControlConfig {
            latency_ms: 20.0,
            spin_us: 200,
            overrun_policy: OverrunPolicy::Skip,
            max_steps: 500,
            motion_poll_ms: 5.0,
            match_rule: None,
            match_min_cosine: None,
            match_ratio: None,
            servo_min_matches: None,
            arrival: ArrivalRule::Logistic,
            arrival_min_matches: None,
            arrival_logistic: None,
            action_selection: ActionSelection::Auto,
            action_seed: 0,
            template_score: crate::template::TemplateScore::default(),
            scan_open_min_m: OpenGate::RUNTIME.open_min_m as f64,
            scan_stop_min_m: OpenGate::RUNTIME.stop_min_m as f64,
            scan_extend_to: OpenGate::RUNTIME.extend_to as i64,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("config {origin}: {message}")]
    Parse { origin: String, message: String },
    #[error("config {origin}: {}", .problems.join("; "))]
    Invalid {
        origin: String,
        problems: Vec<String>,
    },
}

impl Config {
    /// Reads and validates a TOML file.
    pub fn from_file(path: &Path) -> Result<Config, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Parses and validates TOML text; `origin` names it in errors (a path, or "<default>").
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Config, ConfigError> {
        let cfg: Config = toml::from_str(text).map_err(|e| ConfigError::Parse {
            origin: origin.to_string(),
            // toml's message already quotes the offending key and line; keep it one block.
            message: e.to_string().trim_end().to_string(),
        })?;
        cfg.validate().map_err(|problems| ConfigError::Invalid {
            origin: origin.to_string(),
            problems,
        })?;
        Ok(cfg)
    }

    /// Checks every value against its allowed range; returns one message per bad key.
    pub fn validate(&self) -> Result<(), Vec<String>> {
        let mut p = Vec::new();
        let r = &self.robot;
        range_f(
            &mut p,
            "robot.wheel_radius_m",
            r.wheel_radius_m,
            0.005,
            1.0,
            "m",
        );
        range_f(
            &mut p,
            "robot.track_width_m",
            r.track_width_m,
            0.05,
            3.0,
            "m",
        );
        range_f(
            &mut p,
            "robot.max_wheel_speed_mps",
            r.max_wheel_speed_mps,
            0.01,
            5.0,
            "m/s",
        );
        range_f(&mut p, "robot.radius_m", r.radius_m, 0.02, 2.0, "m");
        let c = &self.camera;
        if c.device.is_empty() {
            p.push(
                "camera.device is empty: give a V4L2 device path such as \"/dev/video0\"".into(),
            );
        }
        range_i(&mut p, "camera.width", c.width, 16, 8192, "px");
        range_i(&mut p, "camera.height", c.height, 16, 8192, "px");
        range_i(&mut p, "camera.fps", c.fps, 1, 1000, "Hz");
        range_i(&mut p, "camera.timeout_ms", c.timeout_ms, 10, 60_000, "ms");
        range_f(&mut p, "camera.hfov_deg", c.hfov_deg, 20.0, 179.0, "deg");
        let n = &self.can;
        range_i(&mut p, "can.left_node_id", n.left_node_id, 0, 63, "");
        range_i(&mut p, "can.right_node_id", n.right_node_id, 0, 63, "");
        if n.left_node_id == n.right_node_id {
            p.push(format!(
                "can.left_node_id and can.right_node_id are both {}: each axis needs its own node id",
                n.left_node_id
            ));
        }
        range_i(
            &mut p,
            "can.command_rate_hz",
            n.command_rate_hz,
            5,
            1000,
            "Hz",
        );
        range_i(
            &mut p,
            "can.heartbeat_timeout_ms",
            n.heartbeat_timeout_ms,
            20,
            10_000,
            "ms",
        );
        range_i(
            &mut p,
            "can.drive_watchdog_ms",
            n.drive_watchdog_ms,
            20,
            10_000,
            "ms",
        );
        for (key, v) in [
            ("can.watchdog_timeout_endpoint", n.watchdog_timeout_endpoint),
            ("can.enable_watchdog_endpoint", n.enable_watchdog_endpoint),
        ] {
            if v != -1 {
                range_i(&mut p, key, v, 0, 65535, "(-1: not configured)");
            }
        }
        if !n.firmware_version.is_empty() && parse_firmware(&n.firmware_version).is_none() {
            p.push(format!(
                "can.firmware_version = {:?} is not major.minor.revision, e.g. \"0.6.10\"",
                n.firmware_version
            ));
        }
        if !n.hardware_version.is_empty() && parse_firmware(&n.hardware_version).is_none() {
            p.push(format!(
                "can.hardware_version = {:?} is not major.minor.variant as Get_Version reports \
                 it, e.g. \"5.2.0\" (ODrive S1)",
                n.hardware_version
            ));
        }
        range_i(
            &mut p,
            "can.stop_settle_ms",
            n.stop_settle_ms,
            10,
            10_000,
            "ms",
        );
        range_i(
            &mut p,
            "can.stall_guard_ms",
            n.stall_guard_ms,
            10,
            10_000,
            "ms",
        );
        self.cross_check_timing(&mut p);
        let m = &self.models;
        if m.extractor.is_empty() {
            p.push(
                "models.extractor is empty: give \"xfeat\", an ONNX path or \"builtin:patch\""
                    .into(),
            );
        }
        if m.policy.is_empty() {
            p.push(
                "models.policy is empty: give \"keypointrl\", an ONNX path or \"builtin:servo\""
                    .into(),
            );
        }
        range_i(&mut p, "models.input_width", m.input_width, 32, 1024, "px");
        range_i(
            &mut p,
            "models.input_height",
            m.input_height,
            32,
            1024,
            "px",
        );
        range_i(
            &mut p,
            "models.extractor_upsample",
            m.extractor_upsample,
            1,
            4,
            "",
        );
        if let Some(k) = m.keypoints {
            range_i(
                &mut p,
                "models.keypoints",
                k,
                1,
                crate::features::MAX_KEYPOINTS as i64,
                "",
            );
        }
        for (key, v) in [
            ("models.input_width", m.input_width),
            ("models.input_height", m.input_height),
        ] {
            if v % 8 != 0 {
                p.push(format!(
                    "{key} = {v} must be a multiple of 8 (the extractor works on 8x8 cells)"
                ));
            }
        }
        let l = &self.control;
        range_f(
            &mut p,
            "control.latency_ms",
            l.latency_ms,
            0.1,
            10_000.0,
            "ms",
        );
        range_i(&mut p, "control.spin_us", l.spin_us, 0, 10_000, "us");
        range_i(&mut p, "control.max_steps", l.max_steps, 1, 1_000_000, "");
        range_f(
            &mut p,
            "control.motion_poll_ms",
            l.motion_poll_ms,
            0.1,
            1000.0,
            "ms",
        );
        if let Some(r) = l.match_ratio {
            range_f(&mut p, "control.match_ratio", r, 0.1, 1.0, "");
        }
        if let Some(c) = l.match_min_cosine {
            range_f(&mut p, "control.match_min_cosine", c, 0.0, 1.0, "");
        }
        if let Some(n) = l.servo_min_matches {
            if !(1..=crate::features::MAX_KEYPOINTS as i64).contains(&n) {
                p.push(format!(
                    "control.servo_min_matches = {n} is out of range: allowed 1..={} (a match \
                     count, at most the keypoints per image)",
                    crate::features::MAX_KEYPOINTS
                ));
            }
        }
        // A threshold of the rule not in use would be silently ignored.
        let rule = l.match_rule.unwrap_or(MatchRuleKind::Cosine);
        if rule == MatchRuleKind::Cosine && l.match_ratio.is_some() {
            p.push(
                "control.match_ratio is set but control.match_rule is \"cosine\" (the default), \
                 which ignores it: set control.match_rule = \"ratio\" or remove \
                 control.match_ratio"
                    .into(),
            );
        }
        if rule == MatchRuleKind::Ratio && l.match_min_cosine.is_some() {
            p.push(
                "control.match_min_cosine is set but control.match_rule is \"ratio\", which \
                 ignores it: set control.match_rule = \"cosine\" or remove \
                 control.match_min_cosine"
                    .into(),
            );
        }
        for (key, v) in [
            ("control.scan_open_min_m", l.scan_open_min_m),
            ("control.scan_stop_min_m", l.scan_stop_min_m),
        ] {
            range_f(
                &mut p,
                key,
                v,
                0.0,
                crate::open_space::MAX_FREE_M as f64,
                "m",
            );
        }
        range_i(
            &mut p,
            "control.scan_extend_to",
            l.scan_extend_to,
            0,
            64,
            "steps",
        );
        if let Some(n) = l.arrival_min_matches {
            range_i(
                &mut p,
                "control.arrival_min_matches",
                n,
                1,
                crate::features::MAX_KEYPOINTS as i64,
                "",
            );
        }
        if let Some(lg) = &l.arrival_logistic {
            for (name, v) in [
                ("control.arrival_logistic.bias", lg.bias),
                ("control.arrival_logistic.w_match", lg.w_match),
                ("control.arrival_logistic.w_cos", lg.w_cos),
            ] {
                if !v.is_finite() {
                    p.push(format!("{name} = {v} is not a finite number"));
                }
            }
            range_i(
                &mut p,
                "control.arrival_logistic.match_scale",
                lg.match_scale as i64,
                1,
                crate::features::MAX_KEYPOINTS as i64,
                "",
            );
            range_f(
                &mut p,
                "control.arrival_logistic.p_min",
                lg.p_min as f64,
                0.0,
                1.0,
                "",
            );
        }
        range_i(
            &mut p,
            "control.action_seed",
            l.action_seed,
            0,
            i64::MAX,
            "",
        );
        if p.is_empty() {
            Ok(())
        } else {
            Err(p)
        }
    }

    /// Keypoints per image, K (`models.keypoints`, else the default).
    pub fn keypoints(&self) -> usize {
        self.models
            .keypoints
            .map_or(crate::features::DEFAULT_KEYPOINTS, |k| k as usize)
    }

    /// The matcher (`control.match_rule` and its threshold, else the defaults).
    pub fn match_rule(&self) -> crate::features::MatchRule {
        use crate::features::{MatchRule, DEFAULT_MIN_COSINE, DEFAULT_RATIO};
        let c = &self.control;
        match c.match_rule.unwrap_or(MatchRuleKind::Cosine) {
            MatchRuleKind::Cosine => MatchRule::Cosine {
                min_similarity: c.match_min_cosine.map_or(DEFAULT_MIN_COSINE, |v| v as f32),
            },
            MatchRuleKind::Ratio => MatchRule::Ratio {
                ratio: c.match_ratio.map_or(DEFAULT_RATIO, |v| v as f32),
            },
        }
    }

    /// The match-count arrival threshold (`control.arrival_min_matches`, else the matcher's
    /// default).
    pub fn arrival_min_matches(&self) -> usize {
        self.control.arrival_min_matches.map_or_else(
            || crate::arrival::MatchCountArrival::default_for(self.match_rule()),
            |n| n as usize,
        )
    }

    /// The learned arrival detector (`control.arrival_logistic`, else the matcher's fit).
    pub fn arrival_logistic(&self) -> crate::arrival::LogisticArrival {
        self.control
            .arrival_logistic
            .unwrap_or_else(|| crate::arrival::LogisticArrival::default_for(self.match_rule()))
    }

    /// The servo gate of the hand-written policies (`control.servo_min_matches`, else the
    /// matcher's default).
    pub fn servo_min_matches(&self) -> usize {
        self.control.servo_min_matches.map_or_else(
            || crate::placeholder::default_servo_min_matches(self.match_rule()),
            |n| n as usize,
        )
    }

    /// Takes a policy's observation (keypoints per image and matcher) for the keys left
    /// unset; a key set to another value is an error naming the key and the value to set.
    pub fn adopt_observation(
        &mut self,
        policy: &str,
        keypoints: usize,
        rule: crate::features::MatchRule,
    ) -> Result<(), String> {
        use crate::features::MatchRule;
        match self.models.keypoints {
            Some(k) if k as usize != keypoints => {
                return Err(format!(
                    "models.policy = {policy:?} was trained with {keypoints} keypoints per image \
                     (metadata kprl.keypoints) but models.keypoints = {k}: set models.keypoints \
                     = {keypoints} or leave it unset"
                ))
            }
            _ => self.models.keypoints = Some(keypoints as i64),
        }
        let (kind, key, threshold) = match rule {
            MatchRule::Cosine { min_similarity } => (
                MatchRuleKind::Cosine,
                "control.match_min_cosine",
                min_similarity,
            ),
            MatchRule::Ratio { ratio } => (MatchRuleKind::Ratio, "control.match_ratio", ratio),
        };
        let name = |k: MatchRuleKind| match k {
            MatchRuleKind::Cosine => "cosine",
            MatchRuleKind::Ratio => "ratio",
        };
        match self.control.match_rule {
            Some(k) if k != kind => {
                return Err(format!(
                    "models.policy = {policy:?} was trained with the {:?} matcher (metadata \
                     kprl.match_rule) but control.match_rule = {:?}: set control.match_rule = \
                     {:?} or leave it unset",
                    name(kind),
                    name(k),
                    name(kind)
                ))
            }
            _ => self.control.match_rule = Some(kind),
        }
        let slot = match kind {
            MatchRuleKind::Cosine => &mut self.control.match_min_cosine,
            MatchRuleKind::Ratio => &mut self.control.match_ratio,
        };
        match *slot {
            Some(v) if (v - threshold as f64).abs() > 1e-4 => Err(format!(
                "models.policy = {policy:?} was trained with {key} = {threshold} (metadata \
                 kprl.match_threshold) but {key} = {v}: set {key} = {threshold} or leave it \
                 unset"
            )),
            _ => {
                // The f32's shortest decimal (0.82, not 0.8199999928474426).
                *slot = Some(threshold.to_string().parse().unwrap_or(threshold as f64));
                Ok(())
            }
        }
    }

    /// Timing keys that are each in range but cannot work together; every message names
    /// both keys.
    fn cross_check_timing(&self, p: &mut Vec<String>) {
        let (n, l) = (&self.can, &self.control);
        if n.command_rate_hz <= 0 || n.drive_watchdog_ms <= 0 || !l.latency_ms.is_finite() {
            return; // the range checks report these
        }
        let period_ms = 1000.0 / n.command_rate_hz as f64;
        let wd = n.drive_watchdog_ms as f64;
        if wd < 2.0 * period_ms {
            p.push(format!(
                "can.drive_watchdog_ms = {} is shorter than two command periods at \
                 can.command_rate_hz = {} ({period_ms:.0} ms each): the drives would disarm \
                 between two setpoints of a motion; raise can.drive_watchdog_ms to at least \
                 {:.0} or can.command_rate_hz",
                n.drive_watchdog_ms,
                n.command_rate_hz,
                2.0 * period_ms
            ));
        }
        // Between two motions the loop perceives for L and sends nothing: the last setpoint
        // of a motion can be a poll period old when the next step's frame is captured, and
        // the next command goes out L later.
        let gap = l.latency_ms + l.motion_poll_ms + period_ms;
        if gap >= wd {
            p.push(format!(
                "control.latency_ms = {} leaves the drives without a frame for up to {gap:.0} ms \
                 (L + control.motion_poll_ms + one command period), which trips \
                 can.drive_watchdog_ms = {}: lower control.latency_ms below {:.0} or raise \
                 can.drive_watchdog_ms above {gap:.0}",
                l.latency_ms,
                n.drive_watchdog_ms,
                wd - l.motion_poll_ms - period_ms
            ));
        }
        let guard = n.stall_guard_ms as f64;
        if guard >= wd {
            p.push(format!(
                "can.stall_guard_ms = {} must be shorter than can.drive_watchdog_ms = {} (the \
                 host's stop must come before the drives disarm and coast)",
                n.stall_guard_ms, n.drive_watchdog_ms
            ));
        }
        if guard < 2.0 * period_ms.max(l.motion_poll_ms) {
            p.push(format!(
                "can.stall_guard_ms = {} is shorter than two command periods \
                 (can.command_rate_hz = {}) or two control.motion_poll_ms ({}): a healthy \
                 loop would trip it",
                n.stall_guard_ms, n.command_rate_hz, l.motion_poll_ms
            ));
        }
    }

    /// `can.firmware_version` as `[major, minor, revision]`, if set and well-formed.
    pub fn firmware_version(&self) -> Option<[u8; 3]> {
        parse_firmware(&self.can.firmware_version)
    }

    /// `can.hardware_version` as `[major, minor, variant]`, if set and well-formed.
    pub fn hardware_version(&self) -> Option<[u8; 3]> {
        parse_firmware(&self.can.hardware_version)
    }

    /// The effective configuration as TOML (what `kprl-run --print-config` shows): the
    /// thresholds that follow the matcher are printed with the values in use.
    pub fn to_toml(&self) -> String {
        let mut resolved = self.clone();
        let c = &mut resolved.control;
        c.servo_min_matches = Some(self.servo_min_matches() as i64);
        c.arrival_min_matches = Some(self.arrival_min_matches() as i64);
        c.arrival_logistic = Some(self.arrival_logistic());
        let mut s = String::new();
        let _ = writeln!(s, "# kprl effective configuration");
        s.push_str(
            &toml::to_string_pretty(&resolved).unwrap_or_else(|e| format!("# cannot print: {e}\n")),
        );
        s
    }
}

/// `"0.6.10"` -> `[0, 6, 10]`.
pub fn parse_firmware(s: &str) -> Option<[u8; 3]> {
    let mut it = s.trim().split('.').map(|x| x.parse::<u8>().ok());
    let v = [it.next()??, it.next()??, it.next()??];
    it.next().is_none().then_some(v)
}

fn range_f(p: &mut Vec<String>, key: &str, v: f64, lo: f64, hi: f64, unit: &str) {
    if !(v.is_finite() && v >= lo && v <= hi) {
        p.push(
            format!("{key} = {v} is out of range: allowed {lo} ..= {hi} {unit}")
                .trim_end()
                .to_string(),
        );
    }
}

fn range_i(p: &mut Vec<String>, key: &str, v: i64, lo: i64, hi: i64, unit: &str) {
    if v < lo || v > hi {
        p.push(
            format!("{key} = {v} is out of range: allowed {lo} ..= {hi} {unit}")
                .trim_end()
                .to_string(),
        );
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn template_score_parses_and_defaults_to_learned() {
        use crate::template::TemplateScore;
        assert_eq!(
            Config::default().control.template_score,
            TemplateScore::Learned
        );
        let c = Config::from_toml_str("[control]\ntemplate_score = \"ncc\"\n", "x").unwrap();
        assert_eq!(c.control.template_score, TemplateScore::Ncc);
        let msg = Config::from_toml_str("[control]\ntemplate_score = \"sharp\"\n", "x")
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("template_score") || msg.contains("sharp"),
            "{msg}"
        );
    }

    #[test]
    fn action_selection_parses_and_defaults_to_auto() {
        assert_eq!(
            Config::default().control.action_selection,
            ActionSelection::Auto
        );
        let c = Config::from_toml_str("[control]\naction_selection = \"greedy\"\n", "x").unwrap();
        assert_eq!(c.control.action_selection, ActionSelection::Greedy);
        let c = Config::from_toml_str(
            "[control]\naction_selection = \"sample\"\naction_seed = 42\n",
            "x",
        )
        .unwrap();
        assert_eq!(c.control.action_selection, ActionSelection::Sample);
        assert_eq!(c.control.action_seed, 42);
        let msg = Config::from_toml_str("[control]\naction_selection = \"random\"\n", "x")
            .unwrap_err()
            .to_string();
        assert!(msg.contains("action_selection"), "{msg}");
        let msg = Config::from_toml_str("[control]\naction_seed = -1\n", "x")
            .unwrap_err()
            .to_string();
        assert!(msg.contains("control.action_seed"), "{msg}");
    }

    use super::*;

    #[test]
    fn servo_gate_defaults_by_matcher_and_checks_its_range() {
        let mut c = Config::default();
        assert_eq!(
            c.servo_min_matches(),
            crate::placeholder::COSINE_SERVO_MIN_MATCHES
        );
        c.control.match_rule = Some(MatchRuleKind::Ratio);
        assert_eq!(
            c.servo_min_matches(),
            crate::placeholder::RATIO_SERVO_MIN_MATCHES
        );
        let c: Config = toml::from_str("[control]\nservo_min_matches = 25\n").unwrap();
        assert_eq!(c.servo_min_matches(), 25);
        for bad in [0, 257] {
            let mut c = Config::default();
            c.control.servo_min_matches = Some(bad);
            let e = c.validate().unwrap_err().join("; ");
            assert!(
                e.contains("control.servo_min_matches") && e.contains(&bad.to_string()),
                "{e}"
            );
        }
    }

    #[test]
    fn logistic_arrival_parses_and_is_checked() {
        let c = Config::from_toml_str(
            "[control]\narrival = \"logistic\"\narrival_logistic = { bias = 1.5, w_match = 8.0, w_cos = -7.5, p_min = 0.6 }\n",
            "x",
        )
        .unwrap();
        assert_eq!(c.control.arrival, ArrivalRule::Logistic);
        assert_eq!(c.arrival_logistic().w_cos, -7.5);
        // Written before match_scale existed: fitted at 48.
        assert_eq!(c.arrival_logistic().match_scale, 48);
        let c = Config::from_toml_str(
            "[control]\narrival_logistic = { bias = 1.5, w_match = 8.0, w_cos = -7.5, match_scale = 256, p_min = 0.6 }\n",
            "x",
        )
        .unwrap();
        assert_eq!(c.arrival_logistic().match_scale, 256);
        let err = |text: &str| Config::from_toml_str(text, "x").unwrap_err().to_string();
        let msg = err("[control]\narrival_logistic = { bias = 1.5, w_match = 8.0, w_cos = -7.5, match_scale = 0, p_min = 0.5 }\n");
        assert!(
            msg.contains("control.arrival_logistic.match_scale = 0"),
            "{msg}"
        );
        let msg = err("[control]\narrival_logistic = { bias = 1.5, w_match = 8.0, w_cos = -7.5, p_min = 1.5 }\n");
        assert!(
            msg.contains("control.arrival_logistic.p_min = 1.5"),
            "{msg}"
        );
        let msg = err("[control]\narrival_logistic = { bias = 1.5, w_match = 8.0, p_min = 0.5 }\n");
        assert!(msg.contains("w_cos"), "{msg}");
        let msg = err("[control]\narrival = \"oracle\"\n");
        assert!(
            msg.contains("match-count") && msg.contains("logistic"),
            "{msg}"
        );
    }

    #[test]
    fn timing_keys_that_cannot_work_together_are_refused_naming_both() {
        let err = |text: &str| Config::from_toml_str(text, "x").unwrap_err().to_string();
        let msg = err("[control]\nlatency_ms = 230\n");
        assert!(
            msg.contains("control.latency_ms = 230") && msg.contains("can.drive_watchdog_ms = 250"),
            "{msg}"
        );
        assert!(Config::from_toml_str("[control]\nlatency_ms = 200\n", "x").is_ok());
        let msg = err("[can]\ndrive_watchdog_ms = 20\ncommand_rate_hz = 5\n");
        assert!(
            msg.contains("can.drive_watchdog_ms = 20") && msg.contains("can.command_rate_hz = 5"),
            "{msg}"
        );
        let msg = err("[can]\nstall_guard_ms = 300\n");
        assert!(
            msg.contains("can.stall_guard_ms = 300") && msg.contains("can.drive_watchdog_ms = 250"),
            "{msg}"
        );
        let msg = err("[can]\nfirmware_version = \"0.6\"\n");
        assert!(msg.contains("can.firmware_version"), "{msg}");
        let msg = err("[can]\nhardware_version = \"S1\"\n");
        assert!(msg.contains("can.hardware_version"), "{msg}");
        assert_eq!(parse_firmware("0.6.10"), Some([0, 6, 10]));
        let msg = err("[can]\nenable_watchdog_endpoint = 70000\n");
        assert!(
            msg.contains("can.enable_watchdog_endpoint = 70000"),
            "{msg}"
        );
    }

    #[test]
    fn empty_file_is_the_default_and_valid() {
        let c = Config::from_toml_str("", "<test>").unwrap();
        assert_eq!(c, Config::default());
    }

    #[test]
    fn a_policys_observation_fills_unset_keys_and_refuses_set_ones() {
        use crate::features::MatchRule;
        let ratio = MatchRule::Ratio { ratio: 0.8 };
        let mut c = Config::default();
        assert_eq!(c.match_rule(), MatchRule::default());
        c.adopt_observation("p", 48, ratio).unwrap();
        assert_eq!((c.keypoints(), c.match_rule()), (48, ratio));

        let mut c = Config::from_toml_str("[models]\nkeypoints = 256\n", "x").unwrap();
        let e = c.adopt_observation("p", 48, ratio).unwrap_err();
        assert!(
            e.contains("models.keypoints = 256") && e.contains("set models.keypoints = 48"),
            "{e}"
        );

        let mut c = Config::from_toml_str("[control]\nmatch_rule = \"cosine\"\n", "x").unwrap();
        let e = c.adopt_observation("p", 48, ratio).unwrap_err();
        assert!(e.contains("set control.match_rule = \"ratio\""), "{e}");

        let mut c = Config::from_toml_str("[control]\nmatch_min_cosine = 0.9\n", "x").unwrap();
        let e = c
            .adopt_observation("p", 48, MatchRule::default())
            .unwrap_err();
        assert!(e.contains("set control.match_min_cosine = 0.82"), "{e}");
        // The same values set explicitly are fine.
        let mut c = Config::from_toml_str(
            "[models]\nkeypoints = 48\n[control]\nmatch_rule = \"ratio\"\nmatch_ratio = 0.8\n",
            "x",
        )
        .unwrap();
        c.adopt_observation("p", 48, ratio).unwrap();
        let e = Config::from_toml_str("[control]\nmatch_rule = \"lowe\"\n", "x").unwrap_err();
        assert!(e.to_string().contains("lowe"), "{e}");
    }

    #[test]
    fn unknown_key_is_rejected_by_name() {
        let e = Config::from_toml_str("[control]\nlatency_msec = 5\n", "robot.toml").unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains("latency_msec"), "{msg}");
        assert!(msg.contains("robot.toml"), "{msg}");
        let e = Config::from_toml_str("[camra]\n", "x").unwrap_err();
        assert!(e.to_string().contains("camra"), "{e}");
    }

    #[test]
    fn negative_latency_names_key_and_range() {
        let e = Config::from_toml_str("[control]\nlatency_ms = -5\n", "robot.toml").unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains("control.latency_ms = -5"), "{msg}");
        assert!(msg.contains("allowed 0.1 ..= 10000 ms"), "{msg}");
    }

    #[test]
    fn several_problems_are_all_reported() {
        let text = "[can]\nleft_node_id = 70\nright_node_id = 70\n[models]\ninput_width = 100\n";
        let msg = Config::from_toml_str(text, "x").unwrap_err().to_string();
        assert!(
            msg.contains("can.left_node_id = 70 is out of range"),
            "{msg}"
        );
        assert!(msg.contains("both 70"), "{msg}");
        assert!(
            msg.contains("models.input_width = 100 must be a multiple of 8"),
            "{msg}"
        );
    }

    #[test]
    fn colour_histogram_is_a_boolean() {
        assert!(!Config::default().models.colour_histogram);
        let c = Config::from_toml_str("[models]\ncolour_histogram = true\n", "x").unwrap();
        assert!(c.models.colour_histogram);
        let msg = Config::from_toml_str("[models]\ncolour_histogram = 1\n", "x")
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("colour_histogram") && msg.contains("bool"),
            "{msg}"
        );
    }

    #[test]
    fn keypoints_is_range_checked() {
        assert_eq!(Config::default().models.keypoints, None);
        assert_eq!(
            Config::default().keypoints(),
            crate::features::DEFAULT_KEYPOINTS
        );
        let c = Config::from_toml_str("[models]\nkeypoints = 128\n", "x").unwrap();
        assert_eq!(c.keypoints(), 128);
        for bad in ["0", "257"] {
            let msg = Config::from_toml_str(&format!("[models]\nkeypoints = {bad}\n"), "x")
                .unwrap_err()
                .to_string();
            assert!(
                msg.contains(&format!(
                    "models.keypoints = {bad} is out of range: allowed 1 ..= 256"
                )),
                "{msg}"
            );
        }
    }

    #[test]
    fn extractor_upsample_is_range_checked() {
        let c = Config::from_toml_str("[models]\nextractor_upsample = 2\n", "x").unwrap();
        assert_eq!(c.models.extractor_upsample, 2);
        let msg = Config::from_toml_str("[models]\nextractor_upsample = 0\n", "x")
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("models.extractor_upsample = 0 is out of range: allowed 1 ..= 4"),
            "{msg}"
        );
    }

    #[test]
    fn bad_enum_value_is_named() {
        let msg = Config::from_toml_str("[control]\noverrun_policy = \"ignore\"\n", "x")
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("ignore") && msg.contains("stop") && msg.contains("skip"),
            "{msg}"
        );
    }

    #[test]
    fn printed_config_parses_back_identically() {
        let mut c = Config::default();
        c.control.latency_ms = 33.5;
        c.control.overrun_policy = OverrunPolicy::Stop;
        let text = c.to_toml();
        let back = Config::from_toml_str(&text, "printed").unwrap();
        // The matcher-following thresholds come back set to the values in use.
        assert_eq!(back.to_toml(), text);
        assert_eq!(back.arrival_logistic(), c.arrival_logistic());
        assert_eq!(back.arrival_min_matches(), c.arrival_min_matches());
        assert_eq!(back.servo_min_matches(), c.servo_min_matches());
        let mut unset = back.clone();
        unset.control.servo_min_matches = None;
        unset.control.arrival_min_matches = None;
        unset.control.arrival_logistic = None;
        assert_eq!(unset, c);
    }
}
