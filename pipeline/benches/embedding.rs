//! Geodesics and the correspondence embedding on the stand-in hand (data/hand_model):
//! all-pairs geodesic time on one and two threads, then the default 10 000-step
//! embedding on two threads with its final loss and quality figures. Also checks that
//! one and two threads give the same bits. Run: `cargo bench -p pipeline --bench embedding`.
//! `EMBED_STEPS=N` shortens the run.

use pipeline::embed::{self, EmbedConfig};
use pipeline::geometry::geodesic::Surface;
use pipeline::hand::{LoadOptions, ManoModel, SMPLX_FINGERTIPS, Side};
use std::time::Instant;

fn main() {
    let path = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/hand_model/MANO_RIGHT.pkl");
    let model =
        ManoModel::load(&path, &LoadOptions { side: Some(Side::Right), ..LoadOptions::default() }).expect("hand model");
    let surface = Surface::new(&model.v_template, &model.faces).expect("surface");
    let n = model.num_vertices();
    let mut geodesic = Vec::new();
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        let start = Instant::now();
        geodesic = pool.install(|| surface.all_pairs()).expect("geodesics");
        println!("all-pairs geodesics, {n} vertices, {threads} thread(s): {:.2} s", start.elapsed().as_secs_f64());
    }
    let steps = std::env::var("EMBED_STEPS").ok().and_then(|s| s.parse().ok()).unwrap_or(10_000);
    let config = EmbedConfig { steps, ..EmbedConfig::default() };
    let short = EmbedConfig { steps: 50, ..config.clone() };
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    let start = Instant::now();
    let a = one.install(|| embed::optimise(&geodesic, n, &short, 50, |_, _| {})).unwrap();
    let one_thread = start.elapsed().as_secs_f64() / 50.0;
    let start = Instant::now();
    let b = two.install(|| embed::optimise(&geodesic, n, &short, 50, |_, _| {})).unwrap();
    let two_threads = start.elapsed().as_secs_f64() / 50.0;
    println!(
        "embedding step: {:.2} ms on 1 thread, {:.2} ms on 2; same bits on 1 and 2 threads: {}",
        one_thread * 1e3,
        two_threads * 1e3,
        a.values == b.values
    );
    let start = Instant::now();
    let embedding = two
        .install(|| {
            embed::optimise(&geodesic, n, &config, 1000, |step, loss| println!("  step {step:>6}: loss {loss:.6}"))
        })
        .unwrap();
    let elapsed = start.elapsed().as_secs_f64();
    let q = embed::quality(&embedding, &geodesic, config.sigma, &SMPLX_FINGERTIPS);
    println!("{steps} embedding steps on 2 threads: {elapsed:.1} s, final loss {:.6}", embedding.final_loss);
    println!(
        "Spearman(embedding distance, geodesic) over {} pairs with G < 3σ: {:.4}; max fingertip-pair Φ_emb: {:.4}",
        q.near_pairs, q.spearman_near, q.fingertip_max_phi
    );
}
