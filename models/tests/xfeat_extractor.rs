//! The converted XFeat model in tract, through the runtime's extractor: keypoints, matches
//! under a known warp, a negative control, and contract checks at load.

mod common;

use common::*;
use kprl_models::onnx;
use kprl_models::xfeat::{build_xfeat, XFeatConfig};
use runtime::onnx_extractor::{LoadError, OnnxExtractor, OnnxExtractorConfig};

#[test]
fn xfeat_matches_reproject_within_3px() {
    let Some(wheel) = wheel() else { return };
    let sd = state_dict(&wheel);
    let path = build_onnx(&sd, "xfeat_ok");
    reprojection_check("f32", &path);
}

#[test]
fn xfeat_int8_matches_reproject_within_3px() {
    let Some(wheel) = wheel() else { return };
    let sd = state_dict(&wheel);
    let path = build_int8_onnx(&sd, "xfeat_int8");
    reprojection_check("int8", &path);
}

/// Textures of the shift (each must pass) and of the harder warp (judged over all: 12, as
/// 3 gave ~55 matches, +-5 points of sampling noise around the 80 % threshold).
const SHIFT_SEEDS: [u64; 3] = [1, 2, 3];
const WARP_SEEDS: [u64; 12] = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12];

fn reprojection_check(variant: &str, path: &std::path::Path) {
    let mut ex = load(path);
    for (i, (name, warp)) in warps().into_iter().enumerate() {
        let (mut good, mut all) = (0, 0);
        let seeds: &[u64] = if i == 0 { &SHIFT_SEEDS } else { &WARP_SEEDS };
        for &seed in seeds {
            let r = check_pair(&mut ex, seed, &warp);
            println!(
                "{variant} {name}, seed {seed}: {} / {} keypoints, {} matches, {:.1} % within 3 px, median error {:.2} px",
                r.keypoints_a,
                r.keypoints_b,
                r.matches,
                100.0 * r.fraction(),
                r.median_err_px
            );
            good += r.within_3px;
            all += r.matches;
            // The shift must pass on every seed; the harder warp is judged over all seeds.
            if i == 0 {
                assert!(r.passes(), "{name}, seed {seed}: {r:?}");
            } else {
                assert!(r.keypoints_a >= 48 && r.keypoints_b >= 48, "{name}: {r:?}");
            }
        }
        let frac = good as f64 / all.max(1) as f64;
        println!(
            "{variant} {name}: {good} / {all} = {:.1} % of matches within 3 px",
            100.0 * frac
        );
        assert!(
            all >= 36 && frac >= 0.8,
            "{name}: {good} / {all} within 3 px"
        );
    }
}

/// Negative control: the same check must fail when one conv layer is zeroed.
#[test]
fn zeroed_conv_layer_fails_the_check() {
    let Some(wheel) = wheel() else { return };
    for layer in [
        "block_fusion.0.layer.0.weight",
        "keypoint_head.1.layer.0.weight",
    ] {
        let mut sd = state_dict(&wheel);
        sd.get_mut(layer).unwrap().data.fill(0.0);
        let path = build_onnx(&sd, "xfeat_zeroed");
        let mut ex = load(&path);
        let (name, warp) = &warps()[0];
        let r = check_pair(&mut ex, 1, warp);
        println!("{layer} zeroed, {name}: {r:?}");
        assert!(
            !r.passes(),
            "{layer} zeroed and the check still passes: {r:?}"
        );
    }
}

fn write(model: &tract_onnx::pb::ModelProto, name: &str) -> std::path::PathBuf {
    let p = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
    std::fs::write(&p, onnx::encode(model)).unwrap();
    p
}

#[test]
fn wrong_contract_is_refused_naming_the_culprit() {
    let Some(wheel) = wheel() else { return };
    let sd = state_dict(&wheel);
    let good = build_xfeat(&sd, &XFeatConfig::default()).unwrap();
    let cfg = OnnxExtractorConfig::default();

    // An output renamed.
    let mut m = good.clone();
    let g = m.graph.as_mut().unwrap();
    for n in &mut g.node {
        for o in &mut n.output {
            if o == "heatmap" {
                *o = "reliability".into();
            }
        }
    }
    g.output
        .iter_mut()
        .find(|o| o.name == "heatmap")
        .unwrap()
        .name = "reliability".into();
    let err = OnnxExtractor::load(write(&m, "renamed.onnx"), &cfg).unwrap_err();
    println!("{err}");
    assert!(
        matches!(
            err,
            LoadError::MissingOutput {
                name: "heatmap",
                ..
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("heatmap"));

    // Metadata says 160x120 but the graph is built for 64x64: shapes disagree.
    let mut m = build_xfeat(
        &sd,
        &XFeatConfig {
            width: 64,
            height: 64,
            ..Default::default()
        },
    )
    .unwrap();
    m.metadata_props = good.metadata_props.clone();
    let err = OnnxExtractor::load(write(&m, "wrong_size.onnx"), &cfg).unwrap_err();
    println!("{err}");
    assert!(
        matches!(err, LoadError::Tract { .. } | LoadError::Shape { .. }),
        "{err}"
    );

    // Not an ONNX file at all.
    let p = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("garbage.onnx");
    std::fs::write(&p, b"not a model").unwrap();
    let err = OnnxExtractor::load(&p, &cfg).unwrap_err();
    println!("{err}");
    assert!(err.to_string().contains("garbage.onnx"));
}
