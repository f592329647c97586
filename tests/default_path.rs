//! What a user runs by default: `kprl-run --backend sim` with the generated XFeat file and
//! the shipped policy (f32 and int8), checked through the run summary's JSON: the robot
//! moved, the observation matched the goal on some step, no fault, and every stage timed.
//!
//! `KPRL_ROOT` points the run at another copy of the models: `scripts/mutation_check.sh`
//! runs this test on mutated copies (a zeroed descriptor head, swapped policy outputs) and
//! shows it fail there and pass on the real files.

mod support;
use support::xfeat_or_skip;

use std::path::PathBuf;
use std::process::Command;

use serde_json::Value;

fn run_default(name: &str, extra: &[&str]) -> Option<Value> {
    xfeat_or_skip()?;
    let json = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("default_path_{name}.json"));
    let _ = std::fs::remove_file(&json);
    let o = Command::new(env!("CARGO_BIN_EXE_kprl-run"))
        .args(["--backend", "sim", "--episodes", "1", "--max-steps", "40"])
        .args(extra)
        .arg("--json")
        .arg(&json)
        .output()
        .expect("spawn kprl-run");
    let (so, se) = (
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr),
    );
    assert!(o.status.success(), "kprl-run {extra:?} failed:\n{so}\n{se}");
    Some(
        serde_json::from_str(&std::fs::read_to_string(&json).expect("the --json summary"))
            .expect("summary JSON"),
    )
}

fn check(s: &Value, extractor: &str, policy: &str) {
    assert_eq!(s["extractor"], extractor, "{s}");
    assert!(
        s["policy"].as_str().unwrap().starts_with(policy),
        "policy {}",
        s["policy"]
    );
    let ep = &s["episodes"][0];
    assert!(ep["fault"].is_null(), "fault: {}", ep["fault"]);
    let steps = ep["steps"].as_u64().unwrap();
    assert!(steps >= 1, "{ep}");
    // Moved: the simulated base drove or turned (path length counts both wheels' travel).
    assert!(ep["path_length_m"].as_f64().unwrap() > 0.05, "{ep}");
    assert_eq!(
        ep["actions"].as_str().unwrap().len() as u64,
        steps - ep["arrived"].as_bool().unwrap() as u64,
        "{ep}"
    );
    // The goal image was matched on some step.
    assert!(
        ep["steps_with_matches"].as_u64().unwrap() >= 1 && ep["max_n_match"].as_u64().unwrap() >= 1,
        "no step matched the goal: {ep}"
    );
    // The perception and policy stages ran once per step.
    let stages = s["stages"].as_array().unwrap();
    for want in ["capture", "extract", "match", "policy"] {
        let row = stages
            .iter()
            .find(|r| r["stage"] == want)
            .unwrap_or_else(|| panic!("no {want} stage: {stages:?}"));
        assert_eq!(row["count"].as_u64().unwrap(), steps, "{row}");
        assert!(row["p50_ns"].as_u64().unwrap() > 0, "{row}");
    }
}

#[test]
fn the_default_run_moves_matches_and_times_every_stage() {
    let Some(s) = run_default("f32", &[]) else {
        return;
    };
    check(&s, "xfeat", "keypointrl");
}

#[test]
fn the_int8_models_run_the_same_way() {
    let Some(s) = run_default(
        "int8",
        &["--extractor", "xfeat-int8", "--policy", "keypointrl-int8"],
    ) else {
        return;
    };
    check(&s, "xfeat-int8", "keypointrl-int8");
}
