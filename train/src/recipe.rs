//! Training recipes: the `kprl-train --config FILE` format.
//!
//! A recipe is a TOML file of `[[stage]]` tables, run in order. Each stage is one training
//! run in `<out>/<name>/`; a later stage may start from an earlier one's weights
//! (`init_from = "<name>"`, with a fresh optimiser, LR schedule and frame count). Unknown
//! keys are refused and every value is range-checked before anything is rendered, as the
//! runtime's config is. Keys left out take the defaults of [`Stage::default`], the paper's
//! method with PPO on the self-supervised reward.
//!
//! ```toml
//! [[stage]]
//! name = "imitate-then-ppo"
//! template_input = true
//! memory_input = true
//! teacher = "scan-memory"
//! bc_frames = 400000
//! ppo_bc_coef = 0.5
//! ```

use std::collections::HashSet;
use std::path::PathBuf;

use runtime::features::{MatchRule, RewardConfig, DEFAULT_KEYPOINTS, MAX_KEYPOINTS};
use runtime::policy_arch::{Fusion, GlobalInput, PolicyArch};
use runtime::scan_memory::OpenGate;
use serde::Deserialize;

use crate::env::{EnvConfig, RewardKind, Teacher};
use crate::ppo::TrainConfig;

/// A recipe that could not be used.
#[derive(Debug, thiserror::Error)]
pub enum RecipeError {
    #[error("{origin}: {message}")]
    Parse { origin: String, message: String },
    #[error("{origin}: {}", problems.join("; "))]
    Invalid {
        origin: String,
        problems: Vec<String>,
    },
}

/// The network a stage trains.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    /// The paper's method: local + global with the situational fusion weight.
    #[default]
    Keypointrl,
    /// Global descriptor only (the NetVLAD baseline analogue).
    GlobalOnly,
    /// Keypoint branch only.
    LocalOnly,
    /// Fixed 0.5 fusion (ablation).
    FixedFusion,
}

impl Variant {
    pub fn fusion(self) -> Fusion {
        match self {
            Variant::Keypointrl => Fusion::Paper,
            Variant::GlobalOnly => Fusion::GlobalOnly,
            Variant::LocalOnly => Fusion::LocalOnly,
            Variant::FixedFusion => Fusion::Fixed,
        }
    }
}

/// The matcher, as the runtime's `control.match_rule`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum MatchRuleKind {
    /// Mutual nearest neighbours with a cosine-similarity floor (XFeat's own rule).
    #[default]
    Cosine,
    /// Mutual nearest neighbours with Lowe's ratio test.
    Ratio,
}

impl MatchRuleKind {
    /// This rule at `threshold` (default 0.82 for cosine, 0.8 for ratio); `None` when the
    /// threshold is outside (0, 1].
    pub fn rule(self, threshold: Option<f32>) -> Option<MatchRule> {
        let (kind, default) = match self {
            MatchRuleKind::Cosine => ("cosine", runtime::features::DEFAULT_MIN_COSINE),
            MatchRuleKind::Ratio => ("ratio", runtime::features::DEFAULT_RATIO),
        };
        let t = threshold.unwrap_or(default);
        if t > 0.0 && t <= 1.0 {
            MatchRule::from_parts(kind, t)
        } else {
            None
        }
    }
}

/// The recipe file: its stages, in the order they run.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Recipe {
    pub stage: Vec<Stage>,
}

/// One training run. The field names are the TOML keys.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Stage {
    /// The stage's folder below `--out` (letters, digits, `-`, `_`, `.`).
    pub name: String,
    /// An earlier stage whose final weights this one starts from.
    pub init_from: Option<String>,
    /// The stage trains with seed `--seed` + this (default: the stage's index, from 0), so
    /// `--seed` shifts every stage of a replicate.
    pub seed_offset: Option<u64>,
    pub variant: Variant,
    /// What the global branch sees: `concat` ([g_obs, g_goal], the paper's Siamese input)
    /// or `similarity` (per-VLAD-cluster similarity and occupancy).
    pub global_input: GlobalInput,
    /// VLAD clusters of the extractor's global descriptor (`kprl-models build-xfeat
    /// --vlad-k`), the blocks of `global_input = "similarity"`.
    pub global_clusters: usize,
    /// The global branch also sees the goal template search (`runtime::template`); the
    /// exported file takes it as its `template` input.
    pub template_input: bool,
    /// The template row is followed by the loop's scan memory (`runtime::scan_memory`);
    /// needs `template_input`.
    pub memory_input: bool,
    /// The scan memory's free-space rules (`control.scan_open_min_m`, `scan_stop_min_m`,
    /// `scan_extend_to`; 0 = off). Default: the runtime's, so a stage with no keys matches
    /// `kprl-run` with no config. The exported file records them (`kprl.scan_gate`).
    pub scan_open_min_m: f32,
    pub scan_stop_min_m: f32,
    pub scan_extend_to: u32,
    /// Factor on the global descriptors' input scale (sqrt(G) times this).
    pub descriptor_gain: f32,
    /// Environment frames the stage trains for, its imitation warm-up included.
    pub frames: u64,
    /// Frames of imitation warm-up (the `teacher`'s actions, DAgger-style mixing) before
    /// PPO; 0 = pure PPO.
    pub bc_frames: u64,
    /// Frames over which the warm-up's expert mixing decays from 1 to 0 (default: all of
    /// `bc_frames`).
    pub bc_mix_frames: Option<u64>,
    /// Worker threads, each with its own extractor, and environments per worker.
    pub workers: usize,
    pub envs_per_worker: usize,
    /// Steps per environment per update.
    pub rollout: usize,
    pub epochs: usize,
    pub minibatches: usize,
    pub lr: f64,
    /// `self-supervised` (the paper: `w_match * Δn_match + 1[success] * r_success`) or
    /// `dense` (Habitat's distance reward; uses the simulator's geodesic distance).
    pub reward: RewardKind,
    pub w_match: f32,
    pub r_success: f32,
    /// Episode step limit during training.
    pub max_steps: u32,
    /// Geodesic start distance of the training episodes, [min, max] metres (the task's,
    /// and every evaluation's, is [1.5, 5]).
    pub start_distance_m: [f64; 2],
    pub ent_coef: f32,
    /// Value-loss weight during the imitation warm-up (default: the PPO weight 0.5).
    pub bc_value_coef: Option<f32>,
    /// Weight of the imitation loss kept in the PPO loss after the warm-up; 0: pure PPO.
    pub ppo_bc_coef: f32,
    /// Who labels the imitation loss: `oracle`, `scan-template` or `scan-memory`.
    pub teacher: Teacher,
    /// Learner sanity check, not deployable: the first match row is the true goal pose.
    /// No ONNX file is exported.
    pub privileged_goal: bool,
    /// Extractor ONNX file the environments observe through (default: the generated XFeat).
    pub extractor: Option<PathBuf>,
    /// Detection scale, as the runtime's `models.extractor_upsample`.
    pub extractor_upsample: u8,
    /// Keypoints per image, K, as the runtime's `models.keypoints`: the policy's match rows
    /// and n_max of the fusion weight.
    pub keypoints: u16,
    pub match_rule: MatchRuleKind,
    /// The rule's threshold (default 0.82 for cosine, 0.8 for ratio).
    pub match_threshold: Option<f32>,
    /// A scan teacher servos on the matches from this many on (default: the matcher's, as
    /// the runtime's `control.servo_min_matches`).
    pub servo_min_matches: Option<u16>,
    /// Append the frame's colour histogram to the global descriptor
    /// (`models.colour_histogram`).
    pub colour_histogram: bool,
    /// Save a checkpoint every this many updates.
    pub checkpoint_every: u64,
    /// Keep the policy every this many frames in `snapshots/frames-NNNNNNN/` (`kprl-train
    /// export` takes one), to choose a checkpoint on the val episodes; 0 = none.
    pub snapshot_every: u64,
}

impl Default for Stage {
    fn default() -> Stage {
        let gate = runtime::control::LoopConfig::default().scan_gate;
        Stage {
            name: String::new(),
            init_from: None,
            seed_offset: None,
            variant: Variant::Keypointrl,
            global_input: GlobalInput::Concat,
            global_clusters: 32,
            template_input: false,
            memory_input: false,
            scan_open_min_m: gate.open_min_m,
            scan_stop_min_m: gate.stop_min_m,
            scan_extend_to: gate.extend_to,
            descriptor_gain: 1.0,
            frames: 1_000_000,
            bc_frames: 0,
            bc_mix_frames: None,
            workers: 2,
            envs_per_worker: 4,
            rollout: 128,
            epochs: 4,
            minibatches: 2,
            lr: 2.5e-4,
            reward: RewardKind::SelfSupervised,
            w_match: 0.1,
            r_success: 10.0,
            max_steps: 500,
            start_distance_m: [1.5, 5.0],
            ent_coef: 0.01,
            bc_value_coef: None,
            ppo_bc_coef: 0.0,
            teacher: Teacher::Oracle,
            privileged_goal: false,
            extractor: None,
            extractor_upsample: 1,
            keypoints: DEFAULT_KEYPOINTS as u16,
            match_rule: MatchRuleKind::Cosine,
            match_threshold: None,
            servo_min_matches: None,
            colour_histogram: false,
            checkpoint_every: 5,
            snapshot_every: 100_000,
        }
    }
}

impl Recipe {
    /// Parses and checks a recipe; `origin` names the file in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Recipe, RecipeError> {
        let recipe: Recipe = toml::from_str(text).map_err(|e| RecipeError::Parse {
            origin: origin.to_string(),
            message: e.to_string().trim_end().to_string(),
        })?;
        recipe.validate().map_err(|problems| RecipeError::Invalid {
            origin: origin.to_string(),
            problems,
        })?;
        Ok(recipe)
    }

    /// One message per bad value, each naming its stage and key.
    pub fn validate(&self) -> Result<(), Vec<String>> {
        let mut p = Vec::new();
        if self.stage.is_empty() {
            p.push("no [[stage]]: a recipe needs at least one".to_string());
        }
        let mut seen = HashSet::new();
        for (i, s) in self.stage.iter().enumerate() {
            let at = if s.name.is_empty() {
                format!("stage {}", i + 1)
            } else {
                format!("stage {:?}", s.name)
            };
            if s.name.is_empty() {
                p.push(format!(
                    "{at}: `name` is missing (the stage's folder below --out)"
                ));
            } else if !s
                .name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
                || s.name.starts_with('.')
            {
                p.push(format!(
                    "{at}: `name` may hold only letters, digits, '-', '_' and '.', not at its start"
                ));
            }
            if let Some(from) = &s.init_from {
                if !seen.contains(from.as_str()) {
                    p.push(format!(
                        "{at}: init_from = {from:?} is not an earlier stage's name"
                    ));
                }
            }
            if !s.name.is_empty() && !seen.insert(s.name.as_str()) {
                p.push(format!("{at}: a stage of this name comes earlier"));
            }
            s.check(&at, &mut p);
        }
        if p.is_empty() {
            Ok(())
        } else {
            Err(p)
        }
    }
}

impl Stage {
    fn check(&self, at: &str, p: &mut Vec<String>) {
        let mut need = |ok: bool, what: String| {
            if !ok {
                p.push(format!("{at}: {what}"));
            }
        };
        for (key, v) in [
            ("workers", self.workers),
            ("envs_per_worker", self.envs_per_worker),
            ("rollout", self.rollout),
            ("epochs", self.epochs),
            ("minibatches", self.minibatches),
            ("global_clusters", self.global_clusters),
        ] {
            need(v >= 1, format!("{key} = {v}: must be at least 1"));
        }
        need(
            self.frames >= 1,
            format!("frames = {}: must be at least 1", self.frames),
        );
        need(
            self.max_steps >= 1,
            format!("max_steps = {}: must be at least 1", self.max_steps),
        );
        need(
            self.checkpoint_every >= 1,
            format!(
                "checkpoint_every = {}: must be at least 1",
                self.checkpoint_every
            ),
        );
        need(
            self.lr.is_finite() && self.lr > 0.0,
            format!("lr = {}: must be a positive number", self.lr),
        );
        need(
            self.descriptor_gain.is_finite() && self.descriptor_gain > 0.0,
            format!(
                "descriptor_gain = {}: must be a positive number",
                self.descriptor_gain
            ),
        );
        for (key, v) in [
            ("ent_coef", self.ent_coef),
            ("ppo_bc_coef", self.ppo_bc_coef),
            ("w_match", self.w_match),
            ("r_success", self.r_success),
            ("scan_open_min_m", self.scan_open_min_m),
            ("scan_stop_min_m", self.scan_stop_min_m),
        ] {
            need(
                v.is_finite() && v >= 0.0,
                format!("{key} = {v}: must be a number >= 0"),
            );
        }
        if let Some(v) = self.bc_value_coef {
            need(
                v.is_finite() && v >= 0.0,
                format!("bc_value_coef = {v}: must be a number >= 0"),
            );
        }
        let [lo, hi] = self.start_distance_m;
        need(
            lo.is_finite() && hi.is_finite() && lo > 0.0 && lo <= hi && hi <= 10.0,
            format!(
                "start_distance_m = [{lo}, {hi}]: expected [min, max] metres with 0 < min <= max <= 10"
            ),
        );
        need(
            (1..=4).contains(&self.extractor_upsample),
            format!(
                "extractor_upsample = {}: allowed 1..=4",
                self.extractor_upsample
            ),
        );
        need(
            (1..=MAX_KEYPOINTS).contains(&(self.keypoints as usize)),
            format!(
                "keypoints = {}: allowed 1..={MAX_KEYPOINTS}",
                self.keypoints
            ),
        );
        if let Some(n) = self.servo_min_matches {
            need(
                (1..=MAX_KEYPOINTS).contains(&(n as usize)),
                format!("servo_min_matches = {n}: allowed 1..={MAX_KEYPOINTS}"),
            );
        }
        if let Some(t) = self.match_threshold {
            need(
                t > 0.0 && t <= 1.0,
                format!("match_threshold = {t}: allowed (0, 1]"),
            );
        }
        need(
            !self.memory_input || self.template_input,
            "memory_input = true needs template_input = true (the memory row follows the template row)"
                .to_string(),
        );
    }

    /// The matcher the stage names (its threshold checked by [`Recipe::validate`]; an
    /// unchecked one out of range gives the rule's default).
    pub fn match_rule(&self) -> MatchRule {
        self.match_rule
            .rule(self.match_threshold)
            .or_else(|| self.match_rule.rule(None))
            .expect("the default threshold is valid")
    }

    /// `servo_min_matches`, else the matcher's default.
    pub fn servo_min_matches(&self) -> usize {
        match self.servo_min_matches {
            Some(n) => n as usize,
            None => runtime::placeholder::default_servo_min_matches(self.match_rule()),
        }
    }

    /// The trainer's config for this stage: `global_dim` is the extractor's global
    /// descriptor size, `init_from` the folder of the stage it starts from.
    pub fn train_config(
        &self,
        global_dim: usize,
        seed: u64,
        init_from: Option<PathBuf>,
    ) -> TrainConfig {
        TrainConfig {
            arch: PolicyArch {
                global_clusters: self.global_clusters,
                descriptor_gain: self.descriptor_gain,
                ..PolicyArch::new(global_dim, self.variant.fusion())
            }
            .with_global_input(self.global_input)
            .with_template_input(self.template_input)
            .with_memory_input(self.memory_input),
            extractor_upsample: self.extractor_upsample as usize,
            keypoints: self.keypoints as usize,
            colour_histogram: self.colour_histogram,
            env: EnvConfig {
                reward: self.reward,
                reward_cfg: RewardConfig {
                    w_match: self.w_match,
                    r_success: self.r_success,
                },
                max_steps: self.max_steps,
                match_rule: self.match_rule(),
                teacher_min_matches: self.servo_min_matches(),
                keypoints: self.keypoints as usize,
                privileged_goal: self.privileged_goal,
                template_input: self.template_input,
                memory_input: self.memory_input,
                teacher: self.teacher,
                scan_gate: OpenGate {
                    open_min_m: self.scan_open_min_m,
                    stop_min_m: self.scan_stop_min_m,
                    extend_to: self.scan_extend_to,
                },
                start_range_m: self.start_distance_m,
            },
            seed,
            frames: self.frames,
            bc_frames: self.bc_frames,
            bc_mix_frames: self.bc_mix_frames,
            workers: self.workers,
            envs_per_worker: self.envs_per_worker,
            rollout: self.rollout,
            epochs: self.epochs,
            minibatches: self.minibatches,
            lr: self.lr,
            lr_final: 0.0,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip: 0.2,
            value_clip: 0.2,
            vf_coef: 0.5,
            bc_vf_coef: self.bc_value_coef,
            ppo_bc_coef: self.ppo_bc_coef,
            ent_coef: self.ent_coef,
            init_from,
            max_grad_norm: 0.5,
            adam_eps: 1e-5,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_left_out_take_the_defaults() {
        let r = Recipe::from_toml_str("[[stage]]\nname = \"a\"\n", "t.toml").unwrap();
        assert_eq!(
            r.stage,
            vec![Stage {
                name: "a".into(),
                ..Stage::default()
            }]
        );
        let c = r.stage[0].train_config(64, 3, None);
        assert_eq!((c.frames, c.seed, c.keypoints), (1_000_000, 3, 256));
        assert_eq!(c.env.match_rule.kind(), "cosine");
    }

    #[test]
    fn every_key_is_read() {
        let text = r#"
            [[stage]]
            name = "one"
            [[stage]]
            name = "two"
            init_from = "one"
            variant = "global-only"
            global_input = "similarity"
            teacher = "scan-memory"
            reward = "dense"
            match_rule = "ratio"
            match_threshold = 0.7
            keypoints = 48
            start_distance_m = [0.5, 2.0]
            template_input = true
            memory_input = true
            bc_value_coef = 0.0
        "#;
        let r = Recipe::from_toml_str(text, "t.toml").unwrap();
        let s = &r.stage[1];
        assert_eq!(s.init_from.as_deref(), Some("one"));
        let c = s.train_config(64, 1, Some("runs/x/one".into()));
        assert_eq!(c.arch.fusion, Fusion::GlobalOnly);
        assert_eq!(c.arch.global_input, GlobalInput::Similarity);
        assert_eq!(c.env.teacher, Teacher::ScanMemory);
        assert_eq!(c.env.reward, RewardKind::Dense);
        assert_eq!(
            (c.env.match_rule.kind(), c.env.match_rule.threshold()),
            ("ratio", 0.7)
        );
        assert_eq!(c.env.start_range_m, [0.5, 2.0]);
        assert_eq!(c.bc_vf_coef, Some(0.0));
        assert!(c.arch.template_input && c.arch.memory_input);
    }

    #[test]
    fn unknown_keys_and_bad_values_are_named() {
        let e = Recipe::from_toml_str("[[stage]]\nname = \"a\"\nframez = 5\n", "r.toml")
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("r.toml") && e.contains("framez"), "{e}");
        let e = Recipe::from_toml_str(
            "[[stage]]\nname = \"a\"\ninit_from = \"b\"\nkeypoints = 300\nmemory_input = true\n[[stage]]\nname = \"a\"\nlr = -1.0\n",
            "r.toml",
        )
        .unwrap_err()
        .to_string();
        for needle in [
            "stage \"a\": init_from = \"b\" is not an earlier stage's name",
            "keypoints = 300: allowed 1..=256",
            "memory_input = true needs template_input = true",
            "a stage of this name comes earlier",
            "lr = -1: must be a positive number",
        ] {
            assert!(e.contains(needle), "{needle:?} in {e}");
        }
        let e = Recipe::from_toml_str("[[stage]]\nname = \"../x\"\n", "r.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("`name` may hold only"), "{e}");
        let e = Recipe::from_toml_str("", "r.toml").unwrap_err().to_string();
        assert!(e.contains("stage"), "{e}");
    }
}
