//! The policy interface: matched-keypoint features + global descriptors in, an action out.
//!
//! The production policy is the KeypointRL network exported to ONNX and run by tract
//! (`onnx_policy`); it carries a recurrent hidden state, reset at the start of every episode.

use crate::features::MatchSet;
use crate::msg::Action;
use crate::scan_memory::ScanMemory;
use crate::template::TemplateMatch;

/// How the loop turns the policy's logits into the action it executes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActionSelection {
    /// What the policy asks for ([`Policy::preferred_action_selection`]):
    /// `sample` for trained ONNX policies (they were trained and evaluated sampling; their
    /// argmax can loop, e.g. the shipped policy succeeds in 0 of 240 held-out episodes
    /// greedily, 41 sampled), unless the file's `kprl.action_selection` metadata says
    /// otherwise; `greedy` for the deterministic builtin servo. The default.
    Auto,
    /// Argmax of the logits (deterministic; ties to the lower action index).
    Greedy,
    /// Sample from softmax(logits) with a seeded generator (`control.action_seed`, reseeded
    /// per episode), as the policy acted during training; reproducible run to run.
    Sample,
}

/// What the policy sees at one step (borrowed from the loop's preallocated buffers).
#[derive(Clone, Copy, Debug)]
pub struct PolicyInput<'a> {
    pub matches: &'a MatchSet,
    pub g_obs: &'a [f32],
    pub g_goal: &'a [f32],
    /// The paper's fusion weight for the global branch.
    pub w_global: f32,
    /// Where the goal image's coarse colour layout best appears in this view.
    pub template: TemplateMatch,
    /// The turns commanded since the last forward step and the best template heading among
    /// them ([`crate::scan_memory`]); the default when the policy does not use the template.
    pub memory: ScanMemory,
}

/// What the policy decided.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PolicyOutput {
    /// Unnormalised action scores, indexed by [`Action::index`].
    pub logits: [f32; Action::COUNT],
    /// Critic's value estimate (0 when the policy has none).
    pub value: f32,
}

impl PolicyOutput {
    /// The greedy (deployment) action: argmax of the logits, ties to the lower index.
    pub fn greedy_action(&self) -> Action {
        let mut best = 0;
        for i in 1..Action::COUNT {
            if self.logits[i] > self.logits[best] {
                best = i;
            }
        }
        Action::ALL[best]
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PolicyError {
    #[error("policy inference failed: {0}")]
    Inference(&'static str),
    #[error("policy produced non-finite logits")]
    NonFinite,
}

pub trait Policy {
    fn name(&self) -> &str;
    /// Clears the recurrent state; called at the start of every episode.
    fn reset(&mut self);
    /// One step. Must not allocate.
    fn step(&mut self, input: &PolicyInput<'_>, out: &mut PolicyOutput) -> Result<(), PolicyError>;
    /// How this policy's logits should become actions when `control.action_selection =
    /// "auto"`: greedy unless the policy says otherwise. Never `Auto`.
    fn preferred_action_selection(&self) -> ActionSelection {
        ActionSelection::Greedy
    }
    /// Whether [`PolicyInput::template`] is read. The loop asks once, at construction, and
    /// skips the goal template search (about twice the cost of matching) when it is not:
    /// the policy then gets [`crate::template::TemplateMatch::default`].
    fn uses_template(&self) -> bool {
        false
    }
}

impl<T: Policy + ?Sized> Policy for Box<T> {
    fn name(&self) -> &str {
        (**self).name()
    }
    fn reset(&mut self) {
        (**self).reset()
    }
    fn step(&mut self, input: &PolicyInput<'_>, out: &mut PolicyOutput) -> Result<(), PolicyError> {
        (**self).step(input, out)
    }
    fn preferred_action_selection(&self) -> ActionSelection {
        (**self).preferred_action_selection()
    }
    fn uses_template(&self) -> bool {
        (**self).uses_template()
    }
}
