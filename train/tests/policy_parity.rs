//! The exported ONNX policy computes what the trainer's network computes.
//!
//! A network with random weights (candle, `train::Net`) is saved as
//! safetensors, exported by `models::policy` and run step by step by the runtime's
//! `OnnxPolicy` (tract) on random inputs with an episode reset in the middle; the trainer's
//! forward runs the same steps both one at a time and as one BPTT sequence (the path PPO
//! trains through). Also: the int8 export stays close, and wrong files are refused.

use runtime::features::{MatchSet, MATCH_FEATURE_DIM};

/// Match rows of the exported files: the trainer's default K.
const K: usize = runtime::features::DEFAULT_KEYPOINTS;
use runtime::msg::Action;
use runtime::onnx_policy::{OnnxPolicy, PolicyLoadError};
use runtime::policy::{Policy, PolicyInput, PolicyOutput};
use runtime::policy_arch::{Fusion, GlobalInput, PolicyArch};
use runtime::scan_memory::ScanMemory;
use runtime::template::{TemplateMatch, TEMPLATE_ROW};
use sim_backend::rng::Rng;
use std::path::PathBuf;
use train::{Net, SeqInput};

const G: usize = 64;
const STEPS: usize = 24;
const RESET_AT: usize = 11;

struct Step {
    /// The scan memory the row's memory entries came from (default without memory).
    memory: ScanMemory,
    rows: Vec<f32>,
    mask: Vec<f32>,
    globals: Vec<f32>,
    w: f32,
    keep: f32,
}

/// Random steps; with `template`, each `globals` row ends in a random template row, and
/// with `memory` then the row of a scan memory that observes those templates and commits
/// random actions (reset with the episode).
fn random_steps(seed: u64, template: bool, memory: bool) -> Vec<Step> {
    let mut rng = Rng::new(seed);
    let mut scan = ScanMemory::default();
    (0..STEPS)
        .map(|t| {
            let n_match = rng.index(K + 1);
            let mut rows = vec![0.0f32; K * MATCH_FEATURE_DIM];
            let mut mask = vec![0.0f32; K];
            for r in 0..n_match {
                for c in 0..MATCH_FEATURE_DIM {
                    rows[r * MATCH_FEATURE_DIM + c] = rng.range_f32(-1.0, 1.0);
                }
                mask[r] = 1.0;
            }
            let mut globals: Vec<f32> = (0..2 * G).map(|_| rng.range_f32(-1.0, 1.0)).collect();
            for half in globals.chunks_mut(G) {
                let n = half.iter().map(|v| v * v).sum::<f32>().sqrt();
                half.iter_mut().for_each(|v| *v /= n);
            }
            if template {
                globals.extend((0..TEMPLATE_ROW).map(|_| rng.range_f32(-1.0, 1.0)));
            }
            if t == 0 || t == RESET_AT {
                scan.reset();
            }
            let mut step_memory = ScanMemory::default();
            if memory {
                let r = &globals[2 * G..];
                scan.observe(
                    &TemplateMatch {
                        score: r[0],
                        scale: r[1],
                        offset: r[2],
                    },
                    f32::INFINITY,
                );
                step_memory = scan;
                globals.extend_from_slice(&scan.row());
                // Mostly turns, so circles complete and the best heading matters.
                let a = [
                    Action::TurnLeft,
                    Action::TurnLeft,
                    Action::TurnRight,
                    Action::Forward,
                ];
                scan.commit(a[rng.index(a.len())]);
            }
            Step {
                memory: step_memory,
                rows,
                mask,
                globals,
                w: rng.range_f32(0.0, 1.0),
                keep: if t == 0 || t == RESET_AT { 0.0 } else { 1.0 },
            }
        })
        .collect()
}

fn tmp(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("policy_parity");
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

fn export(net: &Net, stem: &str) -> (PathBuf, PathBuf) {
    let st = tmp(&format!("{stem}.safetensors"));
    net.save(&st).unwrap();
    let (f, q) = (
        tmp(&format!("{stem}.onnx")),
        tmp(&format!("{stem}_int8.onnx")),
    );
    models::policy::export_policy_files(&net.arch, &st, &f, &q, stem, "test", &Default::default())
        .unwrap();
    (f, q)
}

/// Trainer outputs step by step: (logits, value) per step.
fn trainer_steps(net: &Net, steps: &[Step]) -> Vec<([f32; 3], f32)> {
    let mut h = net.zero_state(1).unwrap();
    steps
        .iter()
        .map(|s| {
            let g2 = s.globals.len();
            let x =
                SeqInput::from_host(1, 1, K, g2, &s.rows, &s.mask, &s.globals, &[s.w], &[s.keep])
                    .unwrap();
            let o = net.forward(&x, &h).unwrap();
            h = o.state;
            let l: Vec<f32> = o.logits.flatten_all().unwrap().to_vec1().unwrap();
            let v: Vec<f32> = o.values.to_vec1().unwrap();
            ([l[0], l[1], l[2]], v[0])
        })
        .collect()
}

/// Trainer outputs as one sequence (BPTT path).
fn trainer_sequence(net: &Net, steps: &[Step]) -> Vec<([f32; 3], f32)> {
    let cat = |f: &dyn Fn(&Step) -> Vec<f32>| steps.iter().flat_map(f).collect::<Vec<f32>>();
    let x = SeqInput::from_host(
        steps.len(),
        1,
        K,
        steps[0].globals.len(),
        &cat(&|s| s.rows.clone()),
        &cat(&|s| s.mask.clone()),
        &cat(&|s| s.globals.clone()),
        &cat(&|s| vec![s.w]),
        &cat(&|s| vec![s.keep]),
    )
    .unwrap();
    let o = net.forward(&x, &net.zero_state(1).unwrap()).unwrap();
    let l: Vec<Vec<f32>> = o.logits.to_vec2().unwrap();
    let v: Vec<f32> = o.values.to_vec1().unwrap();
    l.iter()
        .zip(v)
        .map(|(l, v)| ([l[0], l[1], l[2]], v))
        .collect()
}

fn runtime_steps(policy: &mut OnnxPolicy, steps: &[Step]) -> Vec<([f32; 3], f32)> {
    let mut ms = MatchSet::default();
    steps
        .iter()
        .map(|s| {
            if s.keep == 0.0 {
                policy.reset();
            }
            for r in 0..K {
                ms.rows[r]
                    .copy_from_slice(&s.rows[r * MATCH_FEATURE_DIM..(r + 1) * MATCH_FEATURE_DIM]);
            }
            ms.mask[..K].copy_from_slice(&s.mask);
            let input = PolicyInput {
                matches: &ms,
                g_obs: &s.globals[..G],
                g_goal: &s.globals[G..2 * G],
                w_global: s.w,
                memory: s.memory,
                template: match s.globals.get(2 * G..2 * G + TEMPLATE_ROW) {
                    Some(&[score, scale, offset]) => TemplateMatch {
                        score,
                        scale,
                        offset,
                    },
                    _ => TemplateMatch::default(),
                },
            };
            let mut out = PolicyOutput::default();
            policy.step(&input, &mut out).unwrap();
            (out.logits, out.value)
        })
        .collect()
}

fn max_diff(a: &[([f32; 3], f32)], b: &[([f32; 3], f32)]) -> f32 {
    a.iter()
        .zip(b)
        .flat_map(|(x, y)| {
            (0..3)
                .map(move |i| (x.0[i] - y.0[i]).abs())
                .chain(std::iter::once((x.1 - y.1).abs()))
        })
        .fold(0.0, f32::max)
}

fn spread(a: &[([f32; 3], f32)]) -> f32 {
    // How much the outputs vary at all (so "equal" is not "all zero").
    let l0: Vec<f32> = a.iter().map(|x| x.0[0] - x.0[1]).collect();
    l0.iter().cloned().fold(f32::NEG_INFINITY, f32::max)
        - l0.iter().cloned().fold(f32::INFINITY, f32::min)
}

#[test]
fn onnx_policy_matches_the_trainer_forward() {
    for (fusion, input, template, memory) in [
        (Fusion::Paper, GlobalInput::Concat, false, false),
        (Fusion::GlobalOnly, GlobalInput::Concat, false, false),
        (Fusion::Paper, GlobalInput::Similarity, false, false),
        (Fusion::Paper, GlobalInput::Concat, true, false),
        (Fusion::Paper, GlobalInput::Concat, true, true),
    ] {
        let arch = PolicyArch {
            // A non-default gain with the memory: the export must carry it too.
            descriptor_gain: if memory { 0.1 } else { 1.0 },
            ..PolicyArch::new(G, fusion)
        }
        .with_global_input(input)
        .with_template_input(template)
        .with_memory_input(memory);
        let mut net = Net::new(arch, 7).unwrap();
        // Larger weights than the init so the outputs vary visibly.
        for (_, v) in net.vars() {
            let t = (v.as_tensor() * 4.0).unwrap();
            v.set(&t).unwrap();
        }
        let _ = &mut net;
        let (f32_file, int8_file) = export(
            &net,
            &format!("{}-{}-{template}-{memory}", fusion.as_str(), input.as_str()),
        );
        let steps = random_steps(3, template, memory);
        let a = trainer_steps(&net, &steps);
        let s = trainer_sequence(&net, &steps);
        let mut p = OnnxPolicy::load(&f32_file, G).unwrap();
        assert_eq!(p.template_input(), template);
        assert_eq!(p.memory_input(), memory);
        // The loop searches only for a policy that reads the template.
        assert_eq!(p.uses_template(), template);
        let b = runtime_steps(&mut p, &steps);
        let d_seq = max_diff(&a, &s);
        let d_rt = max_diff(&a, &b);
        eprintln!(
            "{}: trainer step vs sequence {d_seq:.2e}, trainer vs tract {d_rt:.2e}, logit spread {:.3}",
            fusion.as_str(),
            spread(&a)
        );
        assert!(
            spread(&a) > 0.05,
            "outputs barely vary; the check would be vacuous"
        );
        assert!(
            d_seq < 1e-4,
            "BPTT sequence differs from step-by-step: {d_seq}"
        );
        assert!(
            d_rt < 1e-4,
            "tract's ONNX policy differs from the trainer: {d_rt}"
        );
        if template {
            // The template row is used: zeroing it changes what tract computes.
            let mut blank = random_steps(3, true, memory);
            blank
                .iter_mut()
                .for_each(|s| s.globals[2 * G..].iter_mut().for_each(|v| *v = 0.0));
            let z = runtime_steps(&mut p, &blank);
            assert!(max_diff(&b, &z) > 1e-3, "the template input has no effect");
        }
        if memory {
            // The memory is used: forgetting it (the template row kept) changes the output.
            let mut forgot = random_steps(3, true, true);
            forgot.iter_mut().for_each(|s| {
                s.memory = ScanMemory::default();
                s.globals.truncate(2 * G + TEMPLATE_ROW);
                s.globals.extend_from_slice(&ScanMemory::default().row());
            });
            let z = runtime_steps(&mut p, &forgot);
            assert!(max_diff(&b, &z) > 1e-3, "the memory input has no effect");
        }

        // int8 weights: close, and the same greedy action on almost every step.
        let mut q = OnnxPolicy::load(&int8_file, G).unwrap();
        let c = runtime_steps(&mut q, &steps);
        let d_q = max_diff(&a, &c);
        let argmax = |x: &[f32; 3]| (0..3).fold(0, |b, i| if x[i] > x[b] { i } else { b });
        let agree = a
            .iter()
            .zip(&c)
            .filter(|(x, y)| argmax(&x.0) == argmax(&y.0))
            .count();
        eprintln!(
            "{}: int8 max diff {d_q:.3e}, greedy agreement {agree}/{STEPS}",
            fusion.as_str()
        );
        assert!(
            d_q < 0.1 * spread(&a).max(1.0),
            "int8 policy too far from f32: {d_q}"
        );
        assert!(
            agree >= STEPS - 2,
            "int8 greedy actions disagree on {} steps",
            STEPS - agree
        );
    }
}

#[test]
fn perturbed_weights_are_detected() {
    // Negative control for the parity check: one changed GRU bias must show up.
    let net = Net::new(PolicyArch::new(G, Fusion::Paper), 9).unwrap();
    let (f, _) = export(&net, "control");
    let steps = random_steps(4, false, false);
    let a = trainer_steps(&net, &steps);
    for (name, v) in net.vars() {
        if name == runtime::policy_arch::names::CORE_GRU_B_HH {
            v.set(&(v.as_tensor() + 0.5).unwrap()).unwrap();
        }
    }
    let b = trainer_steps(&net, &steps);
    let mut p = OnnxPolicy::load(&f, G).unwrap();
    let c = runtime_steps(&mut p, &steps);
    assert!(max_diff(&a, &c) < 1e-4);
    assert!(max_diff(&b, &c) > 1e-3, "a changed bias went unnoticed");
}

/// Exports `arch` with input `index` (`name`) declared as `dims`, loads it, and returns the
/// message of the [`PolicyLoadError::Shape`] refusal naming that input.
fn refused_with_input(
    arch: &PolicyArch,
    weights: &models::policy::Weights,
    index: usize,
    name: &'static str,
    dims: &[usize],
) -> String {
    let mut m =
        models::policy::policy_model(arch, weights, false, "bad", "test", &Default::default())
            .unwrap();
    m.graph.as_mut().unwrap().input[index] = models::onnx::value_info(name, dims);
    let bad = tmp(&format!("bad_{name}.onnx"));
    std::fs::write(&bad, models::onnx::encode(&m)).unwrap();
    let e = OnnxPolicy::load(&bad, G).unwrap_err();
    let msg = e.to_string();
    assert!(
        matches!(e, PolicyLoadError::Shape { name: n, .. } if n == name),
        "{msg}"
    );
    msg
}

#[test]
fn policy_with_the_wrong_input_size_is_refused() {
    let net = Net::new(PolicyArch::new(G, Fusion::Paper), 5).unwrap();
    let (f, _) = export(&net, "sizes");
    // Policy trained for 64-d global descriptors, extractor gives 2048-d.
    let e = OnnxPolicy::load(&f, 2048).unwrap_err();
    assert!(
        matches!(
            e,
            PolicyLoadError::GlobalDim {
                policy: 64,
                extractor: 2048,
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("2048"), "{e}");

    // A file whose `matches` input is [1, 32, 8] though its metadata says K = 256.
    let w = models::policy::read_safetensors(&tmp("sizes.safetensors")).unwrap();
    let msg = refused_with_input(&net.arch, &w, 0, "matches", &[1, 32, 8]);
    assert!(
        msg.contains(&format!("[1, {K}, 8]")) && msg.contains("32"),
        "{msg}"
    );

    // A `template` input that is neither the template row (3) nor it plus the memory (9).
    let tnet = Net::new(
        PolicyArch::new(G, Fusion::Paper).with_template_input(true),
        5,
    )
    .unwrap();
    export(&tnet, "sizes-template");
    let tw = models::policy::read_safetensors(&tmp("sizes-template.safetensors")).unwrap();
    let msg = refused_with_input(&tnet.arch, &tw, 6, "template", &[1, 5]);
    assert!(
        msg.contains("[1, 3] or [1, 9]") && msg.contains('5'),
        "{msg}"
    );

    // An extractor-contract file (or anything without the policy contract) is refused too.
    let mut m2 =
        models::policy::policy_model(&net.arch, &w, false, "bad", "test", &Default::default())
            .unwrap();
    m2.metadata_props.retain(|p| p.key != "kprl.contract");
    let nometa = tmp("no_contract.onnx");
    std::fs::write(&nometa, models::onnx::encode(&m2)).unwrap();
    let e = OnnxPolicy::load(&nometa, G).unwrap_err();
    assert!(e.to_string().contains("kprl.contract"), "{e}");

    // Not an ONNX file at all.
    let junk = tmp("junk.onnx");
    std::fs::write(&junk, b"not a model").unwrap();
    let e = OnnxPolicy::load(&junk, G).unwrap_err();
    assert!(e.to_string().contains("junk.onnx"), "{e}");
}

/// `control.action_selection = "auto"` asks the policy: an exported file says `sample` (and
/// so does a file without the key, like older shipped ones), the metadata can
/// ask for `greedy`, and anything else is refused at load naming the key.
#[test]
fn preferred_action_selection_comes_from_the_file() {
    use runtime::config::ActionSelection;
    use runtime::onnx_policy::contract::META_ACTION_SELECTION;
    let net = Net::new(PolicyArch::new(G, Fusion::Paper), 6).unwrap();
    let (f, _) = export(&net, "selection");
    let p = OnnxPolicy::load(&f, G).unwrap();
    assert_eq!(p.preferred_action_selection(), ActionSelection::Sample);

    let st = tmp("selection.safetensors");
    let w = models::policy::read_safetensors(&st).unwrap();
    let with = |value: Option<&str>, name: &str| -> PathBuf {
        let mut m =
            models::policy::policy_model(&net.arch, &w, false, "sel", "test", &Default::default())
                .unwrap();
        m.metadata_props.retain(|p| p.key != META_ACTION_SELECTION);
        if let Some(v) = value {
            m.metadata_props
                .push(tract_onnx::pb::StringStringEntryProto {
                    key: META_ACTION_SELECTION.into(),
                    value: v.into(),
                });
        }
        let path = tmp(name);
        std::fs::write(&path, models::onnx::encode(&m)).unwrap();
        path
    };
    let absent = OnnxPolicy::load(with(None, "sel_absent.onnx"), G).unwrap();
    assert_eq!(absent.preferred_action_selection(), ActionSelection::Sample);
    let greedy = OnnxPolicy::load(with(Some("greedy"), "sel_greedy.onnx"), G).unwrap();
    assert_eq!(greedy.preferred_action_selection(), ActionSelection::Greedy);
    let msg = OnnxPolicy::load(with(Some("softmax"), "sel_bad.onnx"), G)
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains(META_ACTION_SELECTION) && msg.contains("softmax"),
        "{msg}"
    );
    // The builtin servo is deterministic.
    assert_eq!(
        runtime::placeholder::ServoPolicy::default().preferred_action_selection(),
        ActionSelection::Greedy
    );
}

/// The keypoint count, matcher and colour histogram a policy was trained with travel in
/// its metadata (`kprl.keypoints`, `kprl.match_rule`, `kprl.match_threshold`,
/// `kprl.colour_histogram`). Start-up takes the first two for keys the config leaves unset
/// and refuses an explicit other value, naming the key to set.
#[test]
fn trained_observation_is_recorded_and_checked_at_start_up() {
    use runtime::config::{Config, MatchRuleKind};
    use runtime::features::MatchRule;
    use runtime::onnx_policy::contract::META_KEYPOINTS;
    use runtime::onnx_policy::TrainedObservation;
    let net = Net::new(PolicyArch::new(G, Fusion::Paper), 8).unwrap();
    let (plain, _) = export(&net, "observed");
    let p = OnnxPolicy::load(&plain, G).unwrap();
    assert_eq!(p.trained_observation(), TrainedObservation::default());

    // A 128-keypoint file trained with the ratio test at 0.9.
    let arch128 = PolicyArch::new(G, Fusion::Paper);
    let net128 = Net::new(arch128, 8).unwrap();
    let st = tmp("observed128.safetensors");
    net128.save(&st).unwrap();
    let w = models::policy::read_safetensors(&st).unwrap();
    let obs = TrainedObservation {
        keypoints: 128,
        match_rule: MatchRule::Ratio { ratio: 0.9 },
        colour_histogram: true,
        template_score: runtime::template::TemplateScore::Ncc,
        scan_gate: runtime::scan_memory::OpenGate {
            open_min_m: 0.8,
            stop_min_m: 0.0,
            extend_to: 0,
        },
    };
    let m = models::policy::policy_model(&arch128, &w, false, "k128", "test", &obs).unwrap();
    let k128 = tmp("observed_k128.onnx");
    std::fs::write(&k128, models::onnx::encode(&m)).unwrap();
    assert_eq!(
        OnnxPolicy::load(&k128, G).unwrap().trained_observation(),
        obs
    );
    assert_eq!(OnnxPolicy::read_observation(&k128).unwrap(), obs);

    let refusal = |cfg: &Config| match kprl::wiring::build_policy(cfg, G) {
        Ok(_) => panic!("build_policy accepted {:?}", cfg.models),
        Err(e) => format!("{e:#}"),
    };
    let adopt_refusal = |cfg: &Config| {
        let mut c = cfg.clone();
        match kprl::wiring::adopt_policy_observation(&mut c) {
            Ok(()) => panic!("adopt_policy_observation accepted {:?}", cfg.models),
            Err(e) => format!("{e:#}"),
        }
    };
    // Unset keys are taken from the file.
    let mut cfg = Config::default();
    cfg.models.policy = k128.display().to_string();
    kprl::wiring::adopt_policy_observation(&mut cfg).unwrap();
    assert_eq!((cfg.keypoints(), cfg.match_rule()), (128, obs.match_rule));
    assert_eq!(cfg.validate(), Ok(()));
    // Explicit other values are refused, naming the key.
    let mut other = Config::default();
    other.models.policy = k128.display().to_string();
    other.models.keypoints = Some(256);
    let msg = adopt_refusal(&other);
    assert!(
        msg.contains("trained with 128 keypoints")
            && msg.contains("set models.keypoints = 128")
            && !msg.contains("  "),
        "{msg}"
    );
    other.models.keypoints = None;
    other.control.match_rule = Some(MatchRuleKind::Cosine);
    let msg = adopt_refusal(&other);
    assert!(msg.contains("set control.match_rule = \"ratio\""), "{msg}");
    other.control.match_rule = Some(MatchRuleKind::Ratio);
    other.control.match_ratio = Some(0.8);
    let msg = adopt_refusal(&other);
    assert!(msg.contains("set control.match_ratio = 0.9"), "{msg}");
    // Built without adopting, the policy is refused rather than run on other rows.
    assert!(refusal(&Config {
        models: runtime::config::ModelsConfig {
            policy: k128.display().to_string(),
            colour_histogram: true,
            ..Config::default().models
        },
        ..Config::default()
    })
    .contains("adopt_policy_observation"));
    let msg = refusal(&cfg);
    assert!(msg.contains("set models.colour_histogram = true"), "{msg}");
    cfg.models.colour_histogram = true;
    // No template input: the template score does not matter (the config's is "learned").
    assert!(kprl::wiring::build_policy(&cfg, G).is_ok());

    // With the template input, a file trained on the other template score is refused,
    // naming the key to set; absent metadata (older files) means "ncc".
    let templ = Net::new(
        PolicyArch::new(G, Fusion::Paper).with_template_input(true),
        8,
    )
    .unwrap();
    let tw = {
        let st = tmp("observed_template.safetensors");
        templ.save(&st).unwrap();
        models::policy::read_safetensors(&st).unwrap()
    };
    let ncc = TrainedObservation {
        template_score: runtime::template::TemplateScore::Ncc,
        ..TrainedObservation::default()
    };
    let mut tm = models::policy::policy_model(&templ.arch, &tw, false, "t", "test", &ncc).unwrap();
    let tpath = tmp("observed_template_ncc.onnx");
    std::fs::write(&tpath, models::onnx::encode(&tm)).unwrap();
    let mut cfg = Config::default();
    cfg.models.policy = tpath.display().to_string();
    let msg = refusal(&cfg);
    assert!(
        msg.contains("\"ncc\" goal template score")
            && msg.contains("set control.template_score = \"ncc\""),
        "{msg}"
    );
    cfg.control.template_score = runtime::template::TemplateScore::Ncc;
    assert!(kprl::wiring::build_policy(&cfg, G).is_ok());
    tm.metadata_props
        .retain(|e| e.key != runtime::onnx_policy::contract::META_TEMPLATE_SCORE);
    std::fs::write(&tpath, models::onnx::encode(&tm)).unwrap();
    let p = OnnxPolicy::load(&tpath, G).unwrap();
    assert_eq!(
        p.trained_observation().template_score,
        runtime::template::TemplateScore::Ncc
    );

    // With the memory input, a file trained with the scan memory's free-space rules is
    // refused under another config, naming both keys; absent metadata means off.
    let mem = Net::new(
        PolicyArch::new(G, Fusion::Paper)
            .with_template_input(true)
            .with_memory_input(true),
        8,
    )
    .unwrap();
    let mw = {
        let st = tmp("observed_memory.safetensors");
        mem.save(&st).unwrap();
        models::policy::read_safetensors(&st).unwrap()
    };
    let gated = TrainedObservation {
        scan_gate: runtime::scan_memory::OpenGate {
            open_min_m: 0.8,
            stop_min_m: 0.2,
            extend_to: 6,
        },
        ..TrainedObservation::default()
    };
    let mut mm = models::policy::policy_model(&mem.arch, &mw, false, "m", "test", &gated).unwrap();
    let mpath = tmp("observed_memory_gated.onnx");
    std::fs::write(&mpath, models::onnx::encode(&mm)).unwrap();
    let mut cfg = Config::default();
    cfg.models.policy = mpath.display().to_string();
    let msg = refusal(&cfg);
    assert!(
        msg.contains("free-space rules \"0.8,0.2,6\"")
            && msg.contains("the config gives \"1,0.3,8\"")
            && msg.contains(
                "set control.scan_open_min_m = 0.8, control.scan_stop_min_m = 0.2 and control.scan_extend_to = 6"
            ),
        "{msg}"
    );
    (cfg.control.scan_open_min_m, cfg.control.scan_stop_min_m) = (0.8, 0.2);
    cfg.control.scan_extend_to = 6;
    assert!(kprl::wiring::build_policy(&cfg, G).is_ok());
    mm.metadata_props
        .retain(|e| e.key != runtime::onnx_policy::contract::META_SCAN_GATE);
    std::fs::write(&mpath, models::onnx::encode(&mm)).unwrap();
    let p = OnnxPolicy::load(&mpath, G).unwrap();
    assert!(!p.trained_observation().scan_gate.is_on());
    assert!(refusal(&cfg).contains("free-space rules \"0,0,0\""));

    // A policy whose global input is the histogram's 512 larger than the extractor's
    // descriptor: the size refusal says which key to set.
    let wide = Net::new(
        PolicyArch::new(G + runtime::features::COLOUR_BINS, Fusion::Paper),
        8,
    )
    .unwrap();
    let (wide_path, _) = export(&wide, "observed_wide");
    let mut cfg = Config::default();
    cfg.models.policy = wide_path.display().to_string();
    let msg = refusal(&cfg);
    assert!(
        msg.contains("takes 576-d global descriptors and the extractor gives 64")
            && msg.contains("set models.colour_histogram = true"),
        "{msg}"
    );

    // A value out of range is refused at load, naming the key.
    let mut bad = m.clone();
    for e in bad.metadata_props.iter_mut() {
        if e.key == META_KEYPOINTS {
            e.value = "300".into();
        }
    }
    let path = tmp("observed_bad.onnx");
    std::fs::write(&path, models::onnx::encode(&bad)).unwrap();
    let msg = OnnxPolicy::load(&path, G).unwrap_err().to_string();
    assert!(msg.contains(META_KEYPOINTS) && msg.contains("300"), "{msg}");
    let mut bad = m.clone();
    for e in bad.metadata_props.iter_mut() {
        if e.key == runtime::onnx_policy::contract::META_COLOUR_HISTOGRAM {
            e.value = "yes".into();
        }
    }
    std::fs::write(&path, models::onnx::encode(&bad)).unwrap();
    let msg = OnnxPolicy::load(&path, G).unwrap_err().to_string();
    assert!(
        msg.contains("kprl.colour_histogram") && msg.contains("\"yes\""),
        "{msg}"
    );
    let mut bad = m.clone();
    for e in bad.metadata_props.iter_mut() {
        if e.key == runtime::onnx_policy::contract::META_SCAN_GATE {
            e.value = "wide".into();
        }
    }
    std::fs::write(&path, models::onnx::encode(&bad)).unwrap();
    let msg = OnnxPolicy::load(&path, G).unwrap_err().to_string();
    assert!(
        msg.contains("kprl.scan_gate") && msg.contains("\"wide\""),
        "{msg}"
    );
}
