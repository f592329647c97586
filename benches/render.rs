//! Render throughput of the simulator on one thread, at 160x120 and 256x256.
//!
//! `cargo bench --bench render`; frames/s = criterion's "thrpt" (elements = frames).
//! Each iteration renders one frame from the next pose of a fixed set of 64 navigable
//! poses spread over a test scene (rooms, doorways, furniture), so the figure is an
//! average over typical views, not one easy view.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use runtime::msg::Frame;
use sim_backend::nav::NavGrid;
use sim_backend::{Pose, Renderer, Scene, TEST_SCENE_SEEDS};
use std::hint::black_box;

fn poses(scene: &Scene, n: usize) -> Vec<Pose> {
    let cells: Vec<(usize, usize)> = scene.nav.navigable_cells().collect();
    let step = (cells.len() / n).max(1);
    cells
        .iter()
        .step_by(step)
        .take(n)
        .enumerate()
        .map(|(k, &(a, b))| {
            let (x, y) = NavGrid::centre_of(a, b);
            Pose::new(x as f64, y as f64, k as f64 * 2.399)
        })
        .collect()
}

fn bench_render(c: &mut Criterion) {
    let scene = Scene::generate(TEST_SCENE_SEEDS[0]);
    let ps = poses(&scene, 64);
    let mut g = c.benchmark_group("render");
    g.throughput(Throughput::Elements(1));
    for (w, h) in [(160u32, 120u32), (256, 256)] {
        let r = Renderer::new(w, h);
        let mut f = Frame::new(w, h);
        let mut k = 0usize;
        g.bench_function(format!("{w}x{h}"), |b| {
            b.iter(|| {
                k = (k + 1) % ps.len();
                r.render(&scene, black_box(ps[k]), &mut f);
                black_box(&f.rgb[0]);
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench_render);
criterion_main!(benches);
