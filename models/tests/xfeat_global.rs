//! The NetVLAD-style global head inside the XFeat ONNX: shape through the runtime, unit norm,
//! and recall@1 of place recognition on held-out procedural "places".

mod common;

use common::*;
use kprl_models::synth::{self, Texture};
use kprl_models::xfeat::{build_xfeat, XFeatConfig};
use kprl_models::{fit_vlad, onnx, VladFit};
use runtime::features::{cosine_distance, Features};
use runtime::perception::Extractor;

#[test]
fn vlad_global_descriptor_recognises_places() {
    let Some(wheel) = wheel() else { return };
    let sd = state_dict(&wheel);
    let mut cfg = XFeatConfig::default();
    let fit = VladFit {
        k: 32,
        images: 48,
        seed: 1,
    };
    cfg.vlad = Some(fit_vlad(&sd, &cfg, &fit, None).unwrap());
    let model = build_xfeat(&sd, &cfg).unwrap();
    let path = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("xfeat_vlad.onnx");
    std::fs::write(&path, onnx::encode(&model)).unwrap();
    let mut ex = load(&path);
    assert_eq!(ex.global_dim(), 32 * 64);
    let (w, h) = ex.input_size();

    // 24 held-out places (textures not used for fitting); the database view and a query view
    // under a different warp.
    let places = 24;
    let mut db: Vec<Vec<f32>> = Vec::new();
    let mut queries: Vec<Vec<f32>> = Vec::new();
    let mut f = Features::boxed(w, h, ex.desc_dim());
    for p in 0..places {
        let tex = Texture::random(10_000 + p, 600.0, 1400, 12.0 + (p % 5) as f64 * 6.0);
        let base = synth::similarity(0.0, 0.0, 0.0, 1.0, 200.0, 200.0);
        let moved = synth::compose(&base, &synth::similarity(80.0, 60.0, 8.0, 1.08, 10.0, -6.0));
        for (view, list) in [(base, &mut db), (moved, &mut queries)] {
            ex.extract(&tex.render(w, h, &view), &mut f).unwrap();
            let n: f32 = f.global.iter().map(|v| v * v).sum::<f32>().sqrt();
            assert!((n - 1.0).abs() < 1e-3, "global norm {n}");
            list.push(f.global.to_vec());
        }
    }
    let mut hits = 0;
    for (qi, q) in queries.iter().enumerate() {
        let best = (0..db.len())
            .min_by(|&a, &b| cosine_distance(q, &db[a]).total_cmp(&cosine_distance(q, &db[b])))
            .unwrap();
        hits += usize::from(best == qi);
    }
    let recall = hits as f64 / places as f64;
    println!(
        "VLAD K=32 (fitted on 48 textures): recall@1 {hits} / {places} = {:.1} %",
        100.0 * recall
    );
    assert!(recall >= 0.8, "recall@1 {recall}");
}
