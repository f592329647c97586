//! Builds the extractor and policy a config names.

use anyhow::{bail, Context as _, Result};
use runtime::config::Config;
use runtime::onnx_extractor::{OnnxExtractor, OnnxExtractorConfig};
use runtime::perception::Extractor;
use runtime::placeholder::{PatchExtractor, ServoPolicy};
use runtime::policy::Policy;

/// The extractor named by `models.extractor`.
pub fn build_extractor(cfg: &Config) -> Result<Box<dyn Extractor>> {
    let (w, h) = (
        cfg.models.input_width as u32,
        cfg.models.input_height as u32,
    );
    match cfg.models.extractor.as_str() {
        "builtin:patch" => Ok(Box::new(PatchExtractor::new(w, h))),
        other if other.starts_with("builtin:") => bail!(
            "models.extractor = {other:?}: unknown builtin; the builtin extractor is \"builtin:patch\""
        ),
        path => {
            let ex = OnnxExtractor::load(path, &OnnxExtractorConfig::default())
                .with_context(|| format!("models.extractor = {path:?}"))?;
            if ex.input_size() != (w, h) {
                let (ew, eh) = ex.input_size();
                bail!(
                    "models.extractor = {path:?} takes {ew}x{eh} input, but models.input_width x \
                     models.input_height is {w}x{h}: set them to {ew} and {eh}, or build the \
                     extractor at {w}x{h}"
                );
            }
            Ok(Box::new(ex))
        }
    }
}

/// The policy named by `models.policy`.
pub fn build_policy(cfg: &Config) -> Result<Box<dyn Policy>> {
    match cfg.models.policy.as_str() {
        "builtin:servo" => Ok(Box::new(ServoPolicy::default())),
        other if other.starts_with("builtin:") => bail!(
            "models.policy = {other:?}: unknown builtin; the builtin policy is \"builtin:servo\""
        ),
        path => bail!(
            "models.policy = {path:?}: ONNX policies are not supported by this build yet; \
             use \"builtin:servo\""
        ),
    }
}

/// Whether a component name is one of the placeholders (flagged in every summary).
pub fn is_placeholder(name: &str) -> bool {
    name.starts_with("placeholder")
}
