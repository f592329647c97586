//! The extractor interface: one image in, local + global [`Features`] out.
//!
//! The production extractor is an ONNX model run by tract (issue: perception); anything that
//! meets this trait can stand in. `extract` is called once per control step (and once per
//! episode for the goal image) and must not allocate after construction.

use crate::features::Features;
use crate::msg::Frame;

/// Errors from running an extractor on the hot path (no owned strings).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PerceptionError {
    #[error("extractor expects {expected_w}x{expected_h} input, got {got_w}x{got_h}")]
    InputSize {
        expected_w: u32,
        expected_h: u32,
        got_w: u32,
        got_h: u32,
    },
    #[error("extractor inference failed: {0}")]
    Inference(&'static str),
    #[error("extractor produced invalid output: {0}")]
    BadOutput(&'static str),
}

pub trait Extractor {
    /// Short name for summaries and logs (e.g. "xfeat-int8").
    fn name(&self) -> &str;
    /// Image size `extract` expects.
    fn input_size(&self) -> (u32, u32);
    /// Local descriptor dimension.
    fn desc_dim(&self) -> usize;
    /// Global descriptor dimension.
    fn global_dim(&self) -> usize;
    /// Extracts features of `frame` into `out` (cleared first). Must not allocate.
    fn extract(&mut self, frame: &Frame, out: &mut Features) -> Result<(), PerceptionError>;
}

impl<T: Extractor + ?Sized> Extractor for Box<T> {
    fn name(&self) -> &str {
        (**self).name()
    }
    fn input_size(&self) -> (u32, u32) {
        (**self).input_size()
    }
    fn desc_dim(&self) -> usize {
        (**self).desc_dim()
    }
    fn global_dim(&self) -> usize {
        (**self).global_dim()
    }
    fn extract(&mut self, frame: &Frame, out: &mut Features) -> Result<(), PerceptionError> {
        (**self).extract(frame, out)
    }
}
