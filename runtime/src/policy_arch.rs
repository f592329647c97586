//! The KeypointRL network's architecture: sizes, the fusion variant and the names of its
//! weights. Shared by the trainer (the `train` crate, which defines the forward pass in
//! the autodiff framework) and the exporter (`models::policy`, which writes the same forward
//! pass as an ONNX step function), so both agree on every tensor without depending on each
//! other.
//!
//! The network (the paper's Fig. 2): each match's 8-d row → FC → ReLU → FC → ReLU, masked
//! mean over matches → FC → ReLU → GRU (local branch); `[g_obs * s, g_goal * s]` → FC → ReLU
//! (global branch, `s = sqrt(G)` so the L2-normalised descriptors have unit-scale entries);
//! `f = w * global + (1 - w) * local` with `w = fusion_a * w_global + fusion_b`; a GRU core
//! on `f`; linear actor (3 logits) and critic heads. GRUs follow PyTorch's convention (gates
//! r, z, n; reset applied after the hidden matmul). Linear weights are `[out, in]`.
//! The recurrent state is `[h_local, h_core]`, `2 * hidden` floats.

use serde::{Deserialize, Serialize};

/// How the global and local branches are combined.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Fusion {
    /// The paper's situational weight `w_global` (KeypointRL).
    Paper,
    /// A fixed 0.5 / 0.5 mix (the fusion ablation).
    Fixed,
    /// Global branch only (the NetVLAD baseline analogue).
    GlobalOnly,
    /// Local (keypoint) branch only.
    LocalOnly,
}

impl Fusion {
    /// `(a, b)` in `w = a * w_global + b`.
    pub fn coefficients(self) -> (f32, f32) {
        match self {
            Fusion::Paper => (1.0, 0.0),
            Fusion::Fixed => (0.0, 0.5),
            Fusion::GlobalOnly => (0.0, 1.0),
            Fusion::LocalOnly => (0.0, 0.0),
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Fusion::Paper => "keypointrl",
            Fusion::Fixed => "fixed-fusion",
            Fusion::GlobalOnly => "global-only",
            Fusion::LocalOnly => "local-only",
        }
    }

    pub fn parse(s: &str) -> Option<Fusion> {
        [
            Fusion::Paper,
            Fusion::Fixed,
            Fusion::GlobalOnly,
            Fusion::LocalOnly,
        ]
        .into_iter()
        .find(|f| f.as_str() == s)
    }
}

/// What the global branch's FC sees.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GlobalInput {
    /// `[g_obs * s, g_goal * s]` (the paper's Siamese concatenation).
    #[default]
    Concat,
    /// `[g_obs * s, K * <g_obs_k, g_goal_k>, K * |g_obs_k|^2, K * |g_goal_k|^2]` for the K
    /// VLAD clusters k (blocks of `global_dim / K`): the per-cluster similarity of the two
    /// views (their sum over k is `K * cos(g_obs, g_goal)`) and which clusters each view
    /// has, instead of the goal's raw descriptor. A linear layer on the concatenation would
    /// have to learn a product to compare the views; here the comparison is an input, and
    /// it does not depend on what the training scenes look like.
    Similarity,
}

impl GlobalInput {
    pub fn as_str(self) -> &'static str {
        match self {
            GlobalInput::Concat => "concat",
            GlobalInput::Similarity => "similarity",
        }
    }
}

fn default_global_clusters() -> usize {
    32
}

/// Sizes and variant of one policy network.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyArch {
    /// Global descriptor size G (the extractor's).
    pub global_dim: usize,
    /// Width of the per-match MLP.
    pub match_hidden: usize,
    /// Width of the branches, the GRUs and the fused vector.
    pub hidden: usize,
    pub fusion: Fusion,
    /// Absent in files written before it existed: the concatenation.
    #[serde(default)]
    pub global_input: GlobalInput,
    /// VLAD clusters K of the global descriptor (blocks for [`GlobalInput::Similarity`]).
    #[serde(default = "default_global_clusters")]
    pub global_clusters: usize,
    /// The global FC also sees the goal template search's row ([`crate::template`]),
    /// fed as the file's optional `template` input. Absent in older files: no.
    #[serde(default)]
    pub template_input: bool,
    /// The template row is followed by the loop's scan memory
    /// ([`crate::scan_memory::ScanMemory::row`]); needs [`Self::template_input`]. Absent in
    /// older files: no.
    #[serde(default)]
    pub memory_input: bool,
    /// Extra factor on the descriptors' scale ([`Self::global_scale`]). Below 1 it slows
    /// how fast the global FC can fit the 2G descriptor entries relative to the few
    /// template and memory entries beside them (Adam moves every weight at the same rate,
    /// so a weight's pull on the output scales with its input). Absent in older files: 1.
    #[serde(default = "default_descriptor_gain")]
    pub descriptor_gain: f32,
}

fn default_descriptor_gain() -> f32 {
    1.0
}

impl PolicyArch {
    pub fn new(global_dim: usize, fusion: Fusion) -> Self {
        PolicyArch {
            global_dim,
            match_hidden: 64,
            hidden: 128,
            fusion,
            global_input: GlobalInput::Concat,
            global_clusters: default_global_clusters(),
            template_input: false,
            memory_input: false,
            descriptor_gain: default_descriptor_gain(),
        }
    }

    /// The same network with (or without) the template row in the global branch.
    pub fn with_template_input(mut self, on: bool) -> Self {
        self.template_input = on;
        self
    }

    /// The same network with (or without) the scan memory after the template row.
    pub fn with_memory_input(mut self, on: bool) -> Self {
        self.memory_input = on;
        self
    }

    /// Host row width of the trainer's `globals`: `[g_obs, g_goal]`, then the template row
    /// when [`Self::template_input`] (and the memory row when [`Self::memory_input`]).
    pub fn globals_row_len(&self) -> usize {
        2 * self.global_dim + self.template_len()
    }

    /// Entries of the file's `template` input, and so in the global FC's input after the
    /// descriptors: 0, 3 (the template row) or 9 (then the scan memory).
    pub fn template_len(&self) -> usize {
        if !self.template_input {
            return 0;
        }
        crate::template::TEMPLATE_ROW
            + if self.memory_input {
                crate::scan_memory::MEMORY_ROW
            } else {
                0
            }
    }

    /// The same network with the global branch fed `input`.
    pub fn with_global_input(mut self, input: GlobalInput) -> Self {
        self.global_input = input;
        self
    }

    /// Why this architecture cannot be built, if it cannot.
    pub fn check(&self) -> Result<(), String> {
        if !(self.descriptor_gain.is_finite() && self.descriptor_gain > 0.0) {
            return Err(format!(
                "descriptor gain {} must be a positive number (a training recipe's descriptor_gain)",
                self.descriptor_gain
            ));
        }
        if self.memory_input && !self.template_input {
            return Err(
                "the scan memory input rides on the template input: set template_input \
                 too (a training recipe's template_input and memory_input)"
                    .into(),
            );
        }
        if self.global_input == GlobalInput::Similarity
            && (self.global_clusters == 0 || !self.global_dim.is_multiple_of(self.global_clusters))
        {
            return Err(format!(
                "global input \"similarity\" needs the global descriptor size ({}) to be a \
                 multiple of the cluster count ({})",
                self.global_dim, self.global_clusters
            ));
        }
        Ok(())
    }

    /// Width of the global FC's input.
    pub fn global_in_dim(&self) -> usize {
        let g = match self.global_input {
            GlobalInput::Concat => 2 * self.global_dim,
            GlobalInput::Similarity => self.global_dim + 3 * self.global_clusters,
        };
        g + self.template_len()
    }

    pub fn state_dim(&self) -> usize {
        2 * self.hidden
    }

    /// Scale applied to both global descriptors before the global FC: sqrt(G) (unit-norm
    /// descriptors become unit-variance entries) times [`Self::descriptor_gain`].
    pub fn global_scale(&self) -> f32 {
        (self.global_dim.max(1) as f32).sqrt() * self.descriptor_gain
    }

    /// Every weight tensor: name and shape `[out, in]` / `[out]`.
    pub fn tensors(&self) -> Vec<(&'static str, Vec<usize>)> {
        let (m, h) = (self.match_hidden, self.hidden);
        let d = crate::features::MATCH_FEATURE_DIM;
        vec![
            (names::MATCH_FC1_W, vec![m, d]),
            (names::MATCH_FC1_B, vec![m]),
            (names::MATCH_FC2_W, vec![m, m]),
            (names::MATCH_FC2_B, vec![m]),
            (names::LOCAL_FC_W, vec![h, m]),
            (names::LOCAL_FC_B, vec![h]),
            (names::LOCAL_GRU_W_IH, vec![3 * h, h]),
            (names::LOCAL_GRU_W_HH, vec![3 * h, h]),
            (names::LOCAL_GRU_B_IH, vec![3 * h]),
            (names::LOCAL_GRU_B_HH, vec![3 * h]),
            (names::GLOBAL_FC_W, vec![h, self.global_in_dim()]),
            (names::GLOBAL_FC_B, vec![h]),
            (names::CORE_GRU_W_IH, vec![3 * h, h]),
            (names::CORE_GRU_W_HH, vec![3 * h, h]),
            (names::CORE_GRU_B_IH, vec![3 * h]),
            (names::CORE_GRU_B_HH, vec![3 * h]),
            (names::ACTOR_W, vec![3, h]),
            (names::ACTOR_B, vec![3]),
            (names::CRITIC_W, vec![1, h]),
            (names::CRITIC_B, vec![1]),
        ]
    }
}

/// Weight names (safetensors keys in the trainer's checkpoints).
pub mod names {
    pub const MATCH_FC1_W: &str = "match.fc1.weight";
    pub const MATCH_FC1_B: &str = "match.fc1.bias";
    pub const MATCH_FC2_W: &str = "match.fc2.weight";
    pub const MATCH_FC2_B: &str = "match.fc2.bias";
    pub const LOCAL_FC_W: &str = "local.fc.weight";
    pub const LOCAL_FC_B: &str = "local.fc.bias";
    pub const LOCAL_GRU_W_IH: &str = "local.gru.w_ih";
    pub const LOCAL_GRU_W_HH: &str = "local.gru.w_hh";
    pub const LOCAL_GRU_B_IH: &str = "local.gru.b_ih";
    pub const LOCAL_GRU_B_HH: &str = "local.gru.b_hh";
    pub const GLOBAL_FC_W: &str = "global.fc.weight";
    pub const GLOBAL_FC_B: &str = "global.fc.bias";
    pub const CORE_GRU_W_IH: &str = "core.gru.w_ih";
    pub const CORE_GRU_W_HH: &str = "core.gru.w_hh";
    pub const CORE_GRU_B_IH: &str = "core.gru.b_ih";
    pub const CORE_GRU_B_HH: &str = "core.gru.b_hh";
    pub const ACTOR_W: &str = "actor.weight";
    pub const ACTOR_B: &str = "actor.bias";
    pub const CRITIC_W: &str = "critic.weight";
    pub const CRITIC_B: &str = "critic.bias";
}
