//! The correspondence embedding on the stand-in hand: it learns, it preserves geodesic
//! neighbourhoods, it is reproducible, and its Parquet file round-trips.

use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use pipeline::embed::{self, EmbedConfig};
use pipeline::geometry::geodesic::Surface;
use pipeline::hand::{LoadOptions, ManoModel, SMPLX_FINGERTIPS, Side};

fn geodesics() -> (Vec<f64>, ManoModel) {
    let path = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/hand_model/MANO_RIGHT.pkl");
    let model = ManoModel::load(&path, &LoadOptions { side: Some(Side::Right), ..LoadOptions::default() }).unwrap();
    let g = Surface::new(&model.v_template, &model.faces).unwrap().all_pairs().unwrap();
    (g, model)
}

#[test]
fn embedding_learns_geodesic_neighbourhoods() {
    let (g, model) = geodesics();
    // fewer steps than the default keep the test short; the benchmark runs all 10 000
    let config = EmbedConfig { steps: 1500, ..EmbedConfig::default() };
    let embedding = embed::optimise(&g, model.num_vertices(), &config, 100, |_, _| {}).unwrap();
    let first = embedding.history.first().unwrap().1;
    assert!(embedding.final_loss < 0.5 * first, "loss {first} → {}", embedding.final_loss);
    assert!(
        embedding.history.windows(5).step_by(5).all(|w| w[4].1 <= w[0].1),
        "loss keeps decreasing: {:?}",
        embedding.history
    );
    let q = embed::quality(&embedding, &g, config.sigma, &SMPLX_FINGERTIPS);
    println!("after {} steps: loss {:.5}, {q:?}", config.steps, embedding.final_loss);
    assert!(q.near_pairs > 1000);
    assert!(q.spearman_near > 0.8, "Spearman {}", q.spearman_near);
    assert!(q.fingertip_max_phi < 0.05, "fingertips Φ_emb {}", q.fingertip_max_phi);
}

#[test]
fn same_seed_same_bits_whatever_the_threads() {
    let (g, model) = geodesics();
    let config = EmbedConfig { steps: 40, ..EmbedConfig::default() };
    let run = |threads| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| embed::optimise(&g, model.num_vertices(), &config, 10, |_, _| {}).unwrap())
    };
    let (a, b, c) = (run(1), run(2), run(3));
    assert_eq!(a.values, b.values);
    assert_eq!(a.values, c.values);
    let other = embed::optimise(&g, model.num_vertices(), &EmbedConfig { seed: 1, ..config }, 10, |_, _| {}).unwrap();
    assert_ne!(a.values, other.values);
}

#[test]
fn parquet_file_round_trips_with_metadata() {
    let n = 5;
    let g: Vec<f64> = (0..n * n).map(|k| ((k / n) as f64 - (k % n) as f64).abs() * 0.01).collect();
    let config = EmbedConfig { steps: 20, dim: 4, ..EmbedConfig::default() };
    let embedding = embed::optimise(&g, n, &config, 10, |_, _| {}).unwrap();
    let dir = std::env::temp_dir().join(format!("manidext-embed-{}", std::process::id()));
    let path = dir.join("hand_embedding.parquet");
    let hash = embed::write_parquet(&path, &embedding, embed::Correspondence::Geodesic, &config, "abc").unwrap();
    assert!(!dir.join("hand_embedding.parquet.partial").exists());
    let file = std::fs::File::open(&path).unwrap();
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).unwrap();
    let kv: std::collections::HashMap<String, String> = builder
        .metadata()
        .file_metadata()
        .key_value_metadata()
        .unwrap()
        .iter()
        .map(|kv| (kv.key.clone(), kv.value.clone().unwrap_or_default()))
        .collect();
    assert_eq!(kv[schemas::hand_embedding::META_EMBEDDING_HASH], hash);
    assert_eq!(kv[schemas::hand_embedding::META_HAND_MODEL_HASH], "abc");
    let stored: EmbedConfig = serde_json::from_str(&kv[schemas::hand_embedding::META_CONFIG]).unwrap();
    assert_eq!(stored, config);
    let batches: Vec<_> = builder.build().unwrap().collect::<Result<_, _>>().unwrap();
    let batch = &batches[0];
    assert_eq!(batch.num_rows(), n);
    let list = batch.column_by_name(schemas::hand_embedding::EMBEDDING).unwrap();
    let list = list.as_any().downcast_ref::<arrow_array::FixedSizeListArray>().unwrap();
    assert_eq!(list.value_length(), 4);
    let values = list.values().as_any().downcast_ref::<arrow_array::Float32Array>().unwrap();
    let want: Vec<f32> = embedding.values.iter().map(|&v| v as f32).collect();
    assert_eq!(values.values().to_vec(), want);
    std::fs::remove_dir_all(&dir).unwrap();
}
