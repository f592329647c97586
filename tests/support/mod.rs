//! Helpers shared by the integration tests (`mod support;` in each test file). Each test
//! binary uses only some of them, hence the `dead_code` allowance.
#![allow(dead_code)]

pub mod alloc;

use runtime::features::Features;
use runtime::hal::{Camera, HalError};
use runtime::msg::{Action, Frame};
use runtime::perception::{Extractor, PerceptionError};
use runtime::placeholder::PatchExtractor;
use runtime::policy::{Policy, PolicyError, PolicyInput, PolicyOutput};
use sim_backend::SimBackend;
use std::process::{Command, Output};

/// The placeholder models: fast, and independent of the generated XFeat files (tests of the
/// default models spawn `kprl-run` without them).
pub const FAST_MODELS: [&str; 4] = ["--extractor", "builtin:patch", "--policy", "builtin:servo"];

/// `kprl-run` with [`FAST_MODELS`] pinned, for further arguments, then `output` or `spawn`.
pub fn kprl_command() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_kprl-run"));
    c.args(FAST_MODELS);
    c
}

/// Runs `kprl-run` with [`FAST_MODELS`] and `args` to the end.
pub fn kprl_run(args: &[&str]) -> Output {
    kprl_command().args(args).output().expect("spawn kprl-run")
}

/// Test policy: the simulator's shortest-path expert (it sees the map), so an episode does
/// real motions and a comparison is about motion execution, not about a policy's luck.
pub struct Expert(pub SimBackend);

impl Policy for Expert {
    fn name(&self) -> &str {
        "expert"
    }
    fn reset(&mut self) {}
    fn step(&mut self, _: &PolicyInput<'_>, out: &mut PolicyOutput) -> Result<(), PolicyError> {
        let a = self.0.oracle_action().unwrap_or(Action::TurnLeft);
        out.logits = [0.0; 3];
        out.logits[a.index()] = 1.0;
        Ok(())
    }
}

/// What a [`SpyCamera`] does before each capture.
pub trait CaptureHook {
    /// Before capture `n` (1-based: capture `k` is step `k`'s); an error is the capture's
    /// result (the inner camera is not asked).
    fn before_capture(&mut self, n: usize) -> Result<(), HalError>;
}

/// A camera that runs its hook before passing each capture on to the inner camera.
pub struct SpyCamera<C, H> {
    pub inner: C,
    pub hook: H,
    n: usize,
}

impl<C, H> SpyCamera<C, H> {
    pub fn new(inner: C, hook: H) -> Self {
        Self { inner, hook, n: 0 }
    }
}

impl<C: Camera, H: CaptureHook> Camera for SpyCamera<C, H> {
    fn resolution(&self) -> (u32, u32) {
        self.inner.resolution()
    }
    fn capture(&mut self, out: &mut Frame) -> Result<(), HalError> {
        self.n += 1;
        self.hook.before_capture(self.n)?;
        self.inner.capture(out)
    }
}

/// What a [`SpyExtractor`] does in place of a plain extraction.
pub trait ExtractHook {
    /// The extractor's name.
    const NAME: &'static str;
    /// Extraction call `n` (0 is the goal image, `k` is step `k`'s): typically some fault or
    /// simulated cost around `inner.extract(frame, out)`.
    fn extract(
        &mut self,
        n: usize,
        inner: &mut PatchExtractor,
        frame: &Frame,
        out: &mut Features,
    ) -> Result<(), PerceptionError>;
}

/// The placeholder extractor, each extraction going through a hook.
pub struct SpyExtractor<H> {
    pub inner: PatchExtractor,
    pub hook: H,
    n: usize,
}

impl<H> SpyExtractor<H> {
    pub fn new(inner: PatchExtractor, hook: H) -> Self {
        Self { inner, hook, n: 0 }
    }
}

impl<H: ExtractHook> Extractor for SpyExtractor<H> {
    fn name(&self) -> &str {
        H::NAME
    }
    fn input_size(&self) -> (u32, u32) {
        self.inner.input_size()
    }
    fn desc_dim(&self) -> usize {
        self.inner.desc_dim()
    }
    fn global_dim(&self) -> usize {
        self.inner.global_dim()
    }
    fn extract(&mut self, frame: &Frame, out: &mut Features) -> Result<(), PerceptionError> {
        let n = self.n;
        self.n += 1;
        self.hook.extract(n, &mut self.inner, frame, out)
    }
}

/// Builds the default XFeat files if needed: `Some(())` when they are there, `None` (skip,
/// with a `SKIPPED:` line) offline, a panic under `KPRL_REQUIRE_XFEAT=1` (CI installs them).
pub fn xfeat_or_skip() -> Option<()> {
    match kprl::xfeat_files::ensure_xfeat(&kprl::xfeat_files::repo_root()) {
        Ok(_) => Some(()),
        Err(e) if std::env::var("KPRL_REQUIRE_XFEAT").as_deref() == Ok("1") => {
            panic!("KPRL_REQUIRE_XFEAT=1 but the XFeat files cannot be built: {e:#}")
        }
        Err(e) => {
            eprintln!("SKIPPED: the XFeat files cannot be built here: {e:#}");
            None
        }
    }
}
