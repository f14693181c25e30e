//! LBS throughput: hands posed per second on a MANO-sized (778-vertex, 10-beta) model,
//! on one thread and on two. Run: `cargo bench --bench lbs`.
//!
//! The model is synthetic (random arrays of MANO's shapes and sparsity): throughput
//! depends only on the sizes, and the real MANO is not shipped.

use pipeline::geometry::rng::SplitMix64;
use pipeline::hand::{ForwardOptions, HandParams, MANO_PARENTS, ManoModel, Orient, Pose, Side};
use std::time::Instant;

/// Deterministic pseudo-random numbers in [-1, 1).
struct Rng(SplitMix64);

impl Rng {
    fn next(&mut self) -> f64 {
        self.0.next_53() / (1u64 << 52) as f64 - 1.0
    }
}

fn synthetic_model(rng: &mut Rng) -> ManoModel {
    let v = 778;
    let weights = (0..v)
        .map(|i| {
            // MANO skinning is sparse: about 3 joints per vertex.
            let mut w = [0.0; 16];
            for k in 0..3 {
                w[(i + 5 * k) % 16] = 1.0 / 3.0;
            }
            w
        })
        .collect();
    let j_regressor = (0..16).map(|j| (0..118).map(|k| ((j * 47 + k * 6) % v, 1.0 / 118.0)).collect()).collect();
    ManoModel {
        side: Side::Right,
        v_template: (0..v).map(|_| [rng.next() * 0.05, rng.next() * 0.05, rng.next() * 0.05]).collect(),
        faces: (0..1538).map(|i| [(i % v) as u32, ((i + 1) % v) as u32, ((i + 2) % v) as u32]).collect(),
        shapedirs: (0..v * 3 * 10).map(|_| rng.next() * 1e-3).collect(),
        num_betas: 10,
        posedirs: (0..v * 3 * 135).map(|_| rng.next() * 1e-3).collect(),
        j_regressor,
        weights,
        parents: MANO_PARENTS,
        hands_components: (0..45 * 45).map(|_| rng.next()).collect(),
        hands_mean: (0..45).map(|_| rng.next() * 0.1).collect(),
        source: None,
    }
}

fn main() {
    let mut rng = Rng(SplitMix64::new(2026));
    let model = synthetic_model(&mut rng);
    let frames: Vec<HandParams> = (0..4000)
        .map(|_| HandParams {
            betas: (0..10).map(|_| rng.next()).collect(),
            global_orient: Orient::AxisAngle([rng.next(), rng.next(), rng.next()]),
            hand_pose: Pose::AxisAngle((0..45).map(|_| rng.next() * 0.5).collect()),
            transl: [rng.next(), rng.next(), rng.next()],
        })
        .collect();
    let options = ForwardOptions::default();
    println!("LBS, 778 vertices, {} hands per run (best of 3)", frames.len());
    let mut rates = Vec::new();
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("thread pool");
        let mut best = f64::INFINITY;
        for _ in 0..3 {
            let start = Instant::now();
            let out = pool.install(|| model.forward_batch(&frames, &options)).expect("forward");
            std::hint::black_box(out);
            best = best.min(start.elapsed().as_secs_f64());
        }
        let rate = frames.len() as f64 / best;
        rates.push(rate);
        println!("  {threads} thread(s): {rate:>9.0} hands/s  ({:.1} µs/hand)", best * 1e6 / frames.len() as f64);
    }
    println!("  speed-up 1 → 2 threads: {:.2}×", rates[1] / rates[0]);
}
