//! The shipped policy file, run by tract in the control loop, computes what onnxruntime
//! computes from the same inputs: 24 steps of the real loop on the simulator (generated
//! XFeat, real matches, template and scan-memory rows), the GRU state carried from step to
//! step on both sides. Inputs and tract's outputs are recorded through the `Policy` seam;
//! `scripts/ort_policy_parity.py` replays them in onnxruntime.
//!
//! Skips with a message without python3 + onnxruntime, unless `KPRL_REQUIRE_ORT=1`.
//! `KPRL_PARITY_ORT_MODEL` makes onnxruntime run another file (`scripts/mutation_check.sh`
//! gives it a mutated copy to show the test fails).

mod support;

use std::path::PathBuf;
use std::process::Command;
use std::sync::{Arc, Mutex};

use kprl::bench::SimBench;
use runtime::clock::SimClock;
use runtime::config::{ActionSelection, Config};
use runtime::control::NeverArrive;
use runtime::onnx_policy::OnnxPolicy;
use runtime::policy::{Policy, PolicyError, PolicyInput, PolicyOutput};
use serde_json::json;

const STEPS: u32 = 24;

/// Delegates to the policy under test and records what it was given and what it gave.
struct Recorder {
    inner: Box<dyn Policy>,
    rows: usize,
    log: Arc<Mutex<Vec<serde_json::Value>>>,
}

impl Policy for Recorder {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn reset(&mut self) {
        self.inner.reset();
        self.log.lock().unwrap().push(json!({ "reset": true }));
    }
    fn step(&mut self, input: &PolicyInput<'_>, out: &mut PolicyOutput) -> Result<(), PolicyError> {
        self.inner.step(input, out)?;
        let k = self.rows;
        let mut template = input.template.row().to_vec();
        template.extend_from_slice(&input.memory.row());
        self.log.lock().unwrap().push(json!({
            "matches": input.matches.rows[..k].as_flattened(),
            "mask": &input.matches.mask[..k],
            "g_obs": input.g_obs,
            "g_goal": input.g_goal,
            "w_global": input.w_global,
            "template": template,
            "logits": out.logits,
            "value": out.value,
        }));
        Ok(())
    }
    fn preferred_action_selection(&self) -> ActionSelection {
        self.inner.preferred_action_selection()
    }
    fn uses_template(&self) -> bool {
        self.inner.uses_template()
    }
}

fn ort_available() -> bool {
    let ok = Command::new("python3")
        .args(["-c", "import onnxruntime, numpy"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if !ok {
        let msg = "SKIPPED: python3 with onnxruntime + numpy not found \
                   (python3 -m pip install -r scripts/requirements-ci.txt)";
        if std::env::var("KPRL_REQUIRE_ORT").as_deref() == Ok("1") {
            panic!("{msg}");
        }
        eprintln!("{msg}");
    }
    ok
}

/// Records `STEPS` loop steps with the shipped policy `name` and checks them in onnxruntime
/// with per-output tolerances `(logits, value)`.
fn parity(name: &str, extractor: &str, tol: (f64, f64)) {
    if !ort_available() {
        return;
    }
    if support::xfeat_or_skip().is_none() {
        return;
    }
    let root = kprl::xfeat_files::repo_root();
    let mut cfg = Config::default();
    cfg.models.policy = name.into();
    cfg.models.extractor = extractor.into();
    kprl::wiring::adopt_policy_observation(&mut cfg).unwrap();
    let file = kprl::wiring::policy_file(name).unwrap().unwrap();
    let rows = OnnxPolicy::read_observation(&file).unwrap().keypoints;
    let ex = kprl::wiring::build_extractor(&cfg).unwrap();
    let pol = kprl::wiring::build_policy(&cfg, ex.global_dim()).unwrap();
    let log = Arc::new(Mutex::new(Vec::new()));
    let rec = Recorder {
        inner: pol,
        rows,
        log: log.clone(),
    };
    let mut b = SimBench::new(SimClock::new(), &cfg, ex, Box::new(rec), false, 1, 11).unwrap();
    for s in 0..STEPS {
        b.lp.step(s, &mut NeverArrive).unwrap();
    }
    let steps: Vec<serde_json::Value> = log
        .lock()
        .unwrap()
        .iter()
        .filter(|v| v.get("reset").is_none())
        .cloned()
        .collect();
    assert_eq!(steps.len(), STEPS as usize);
    // Real inputs: the goal was matched on some step and the template row is filled.
    assert!(
        steps.iter().any(|s| s["mask"]
            .as_array()
            .unwrap()
            .iter()
            .any(|m| m.as_f64() == Some(1.0))),
        "no step had a match: the recorded inputs do not exercise the local branch"
    );
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("shipped_policy_parity");
    std::fs::create_dir_all(&dir).unwrap();
    let io = dir.join(format!("{name}.json"));
    std::fs::write(
        &io,
        serde_json::to_string(&json!({ "steps": steps })).unwrap(),
    )
    .unwrap();
    let model = std::env::var_os("KPRL_PARITY_ORT_MODEL")
        .map(PathBuf::from)
        .unwrap_or(file);
    let o = Command::new("python3")
        .arg(root.join("scripts/ort_policy_parity.py"))
        .arg(&model)
        .arg(&io)
        .args(["--tol-logits", &tol.0.to_string()])
        .args(["--tol-value", &tol.1.to_string()])
        .output()
        .expect("running scripts/ort_policy_parity.py");
    let (so, se) = (
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr),
    );
    eprintln!("{so}{se}");
    assert!(
        o.status.success(),
        "{name}: tract and onnxruntime differ on the recorded steps:\n{so}{se}"
    );
}

#[test]
fn shipped_f32_policy_matches_onnxruntime_over_24_real_steps() {
    parity("keypointrl", "xfeat", (1e-4, 1e-4));
}

#[test]
fn shipped_int8_policy_matches_onnxruntime_over_24_real_steps() {
    // Measured: logits 1.9e-2, value 4.2e-3 (quantised activations round differently).
    parity("keypointrl-int8", "xfeat-int8", (5e-2, 2e-2));
}
