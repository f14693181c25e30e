//! The continuous correspondence embedding of the hand surface (paper §5.2, eq. 4–5;
//! METHOD.md §5): E ∈ R^{V×d} such that `Φ_emb = exp(−‖E_i − E_j‖)` matches
//! `Φ_gt = exp(−G_ij² / 2σ_g²)` under the mean binary cross-entropy over all ordered
//! pairs i ≠ j, with G the geodesic distances on the template mesh.
//!
//! Optimised with Adam on the analytic gradient, full batch. Per pair
//! `ℓ(r) = y r − (1 − y) ln(1 − e^{−r})` with `r = ‖E_i − E_j‖`, `y = Φ_gt`, so
//! `ℓ'(r) = y − (1 − y) / (e^r − 1)`; the diagonal (r = 0, y = 1) is excluded. Each
//! unordered pair is evaluated once; the pairs are split into a fixed number of chunks
//! whose partial gradients are summed in a fixed order, so the same seed gives the same
//! bits whatever the thread count.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::hex::hex;

/// Optimisation settings (METHOD.md §5 defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EmbedConfig {
    /// Embedding width d.
    pub dim: usize,
    /// σ_g in metres.
    pub sigma: f64,
    pub learning_rate: f64,
    pub steps: usize,
    pub seed: u64,
    pub beta1: f64,
    pub beta2: f64,
    /// PyTorch's Adam default (burn's is 1e-5).
    pub epsilon: f64,
}

impl Default for EmbedConfig {
    fn default() -> Self {
        EmbedConfig {
            dim: 16,
            sigma: 0.01,
            learning_rate: 0.01,
            steps: 10_000,
            seed: 0,
            beta1: 0.9,
            beta2: 0.999,
            epsilon: 1e-8,
        }
    }
}

/// Which hand representation the correspondence table E holds (paper §5.2 and Tab. 3).
/// Everything that uses E (stage 1's target, stage 2's condition and residual
/// correspondences, i*, the metrics) reads it from `hand_embedding.parquet`, so the three
/// are one code path with different tables.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Correspondence {
    /// The continuous geodesic embedding of eq. 4–5 ([`optimise`]); d = `EmbedConfig::dim`.
    #[default]
    Geodesic,
    /// Tab. 3 "Part Label": ContactGen's 16 hand parts, one per MANO joint, each vertex in
    /// the part of its largest skinning weight (ties: the lowest joint); the fixed code of a
    /// part is its one-hot vector (d = 16), so two vertices are at distance 0 (same part)
    /// or √2 ([`parts`]).
    Parts,
    /// Tab. 3 "Vertex Coord": the template's rest-pose vertex coordinates, centred on their
    /// mean and in units of [`VERTEX_UNIT`] (d = 3), so `exp(−‖E_i − E_j‖)` falls by e
    /// per centimetre of Euclidean distance, as the geodesic target falls over σ_g = 1 cm
    /// ([`vertex_coordinates`]).
    Vertex,
}

impl Correspondence {
    pub const ALL: [Correspondence; 3] = [Correspondence::Geodesic, Correspondence::Parts, Correspondence::Vertex];

    pub fn name(self) -> &'static str {
        match self {
            Correspondence::Geodesic => "geodesic",
            Correspondence::Parts => "parts",
            Correspondence::Vertex => "vertex",
        }
    }

    pub fn parse(text: &str) -> Result<Correspondence, String> {
        Correspondence::ALL
            .into_iter()
            .find(|c| c.name() == text)
            .ok_or_else(|| format!("correspondence {text:?}: expected \"geodesic\", \"parts\" or \"vertex\""))
    }

    pub fn is_geodesic(&self) -> bool {
        *self == Correspondence::Geodesic
    }
}

impl std::fmt::Display for Correspondence {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Metres per unit of the `vertex` representation (1 cm).
pub const VERTEX_UNIT: f64 = 0.01;

/// The part (MANO joint 0–15) of each vertex: its largest skinning weight, ties to the
/// lowest joint.
pub fn part_labels<const J: usize>(weights: &[[f64; J]]) -> Vec<u8> {
    weights
        .iter()
        .map(|w| {
            let mut best = 0;
            for (j, &x) in w.iter().enumerate() {
                if x > w[best] {
                    best = j;
                }
            }
            best as u8
        })
        .collect()
}

/// The `parts` table: one-hot of [`part_labels`] (d = J).
pub fn parts<const J: usize>(weights: &[[f64; J]]) -> Embedding {
    let labels = part_labels(weights);
    let mut values = vec![0.0; labels.len() * J];
    for (i, &p) in labels.iter().enumerate() {
        values[i * J + usize::from(p)] = 1.0;
    }
    Embedding { vertices: labels.len(), dim: J, values, final_loss: f64::NAN, history: Vec::new() }
}

/// The `vertex` table: `(v_i − mean v) / VERTEX_UNIT` of the rest-pose template (d = 3).
pub fn vertex_coordinates(template: &[[f64; 3]]) -> Embedding {
    let n = template.len().max(1) as f64;
    let mean = [0, 1, 2].map(|a| template.iter().map(|v| v[a]).sum::<f64>() / n);
    let values = template.iter().flat_map(|v| [0, 1, 2].map(|a| (v[a] - mean[a]) / VERTEX_UNIT)).collect();
    Embedding { vertices: template.len(), dim: 3, values, final_loss: f64::NAN, history: Vec::new() }
}

/// The optimised embedding.
#[derive(Clone, Debug, PartialEq)]
pub struct Embedding {
    pub vertices: usize,
    pub dim: usize,
    /// V × d, row-major.
    pub values: Vec<f64>,
    /// Mean BCE after the last step.
    pub final_loss: f64,
    /// (step, loss before that step) every `report_every` steps.
    pub history: Vec<(usize, f64)>,
}

impl Embedding {
    pub fn row(&self, i: usize) -> &[f64] {
        &self.values[i * self.dim..(i + 1) * self.dim]
    }

    /// `‖E_i − E_j‖`.
    pub fn distance(&self, i: usize, j: usize) -> f64 {
        self.row(i).iter().zip(self.row(j)).map(|(a, b)| (a - b) * (a - b)).sum::<f64>().sqrt()
    }
}

/// Why the embedding cannot be computed.
#[derive(Debug, thiserror::Error)]
pub enum EmbedError {
    #[error("geodesic matrix has {found} entries, expected {vertices}² = {}", vertices * vertices)]
    Shape { vertices: usize, found: usize },
    #[error("geodesic distance ({0}, {1}) is not finite: the mesh is not connected")]
    NotFinite(usize, usize),
    #[error("invalid configuration: {0}")]
    Config(String),
}

/// Fixed number of work chunks: independent of the thread count, so sums are reproducible.
const CHUNKS: usize = 16;

/// SplitMix64 → standard normals (Box–Muller): a seeded N(0, 1) initialisation.
fn normal_init(count: usize, seed: u64) -> Vec<f64> {
    let mut rng = crate::geometry::rng::SplitMix64::new(seed ^ 0x5DEE_CE66_D1A4_F87B);
    let mut uniform = move || (rng.next_53() + 0.5) / (1u64 << 53) as f64;
    let mut out = Vec::with_capacity(count + 1);
    while out.len() < count {
        let (u1, u2) = (uniform(), uniform());
        let radius = (-2.0 * u1.ln()).sqrt();
        let angle = 2.0 * std::f64::consts::PI * u2;
        out.push(radius * angle.cos());
        out.push(radius * angle.sin());
    }
    out.truncate(count);
    out
}

/// Rows [start, end) of chunk k, balanced by the number of pairs (i, j > i) they hold.
fn chunk_rows(n: usize) -> Vec<(usize, usize)> {
    let total = n * (n - 1) / 2;
    let mut bounds = Vec::with_capacity(CHUNKS);
    let (mut start, mut acc, mut k) = (0usize, 0usize, 1usize);
    for i in 0..n {
        acc += n - 1 - i;
        if acc * CHUNKS >= total * k && bounds.len() < CHUNKS - 1 {
            bounds.push((start, i + 1));
            start = i + 1;
            k += 1;
        }
    }
    bounds.push((start, n));
    bounds
}

struct Problem<'a> {
    n: usize,
    dim: usize,
    /// Φ_gt for pairs (i, j > i), packed row by row.
    target: &'a [f64],
    row_offset: Vec<usize>,
    chunks: Vec<(usize, usize)>,
}

impl Problem<'_> {
    /// Sum of ℓ over unordered pairs (if `with_loss`) and the gradient of that sum.
    fn evaluate(&self, e: &[f64], with_loss: bool) -> (f64, Vec<f64>) {
        let (n, dim) = (self.n, self.dim);
        let partials: Vec<(f64, Vec<f64>)> = self
            .chunks
            .par_iter()
            .map(|&(start, end)| {
                let mut grad = vec![0.0; n * dim];
                let mut loss = 0.0;
                let mut diff = vec![0.0; dim];
                for i in start..end {
                    let ei = &e[i * dim..(i + 1) * dim];
                    let targets = &self.target[self.row_offset[i]..self.row_offset[i] + (n - 1 - i)];
                    for (k, &y) in targets.iter().enumerate() {
                        let j = i + 1 + k;
                        let ej = &e[j * dim..(j + 1) * dim];
                        let mut r2 = 0.0;
                        for c in 0..dim {
                            diff[c] = ei[c] - ej[c];
                            r2 += diff[c] * diff[c];
                        }
                        let r = r2.sqrt();
                        if r < 1e-12 {
                            continue; // coincident points: no direction to push along
                        }
                        // e^r − 1 (exp_m1 only where cancellation matters: it is slower)
                        let em1 = if r < 0.1 { r.exp_m1() } else { r.exp() - 1.0 };
                        if with_loss {
                            // ln(1 − e^{−r}) = ln(e^r − 1) − r, clamped like torch's BCE (≥ −100)
                            let log_one_minus_p = (em1.ln() - r).max(-100.0);
                            loss += y * r - (1.0 - y) * log_one_minus_p;
                        }
                        let scale = (y - (1.0 - y) / em1) / r;
                        let (gi, rest) = grad.split_at_mut(j * dim);
                        let gi = &mut gi[i * dim..(i + 1) * dim];
                        let gj = &mut rest[..dim];
                        for c in 0..dim {
                            gi[c] += scale * diff[c];
                            gj[c] -= scale * diff[c];
                        }
                    }
                }
                (loss, grad)
            })
            .collect();
        let mut loss = 0.0;
        let mut grad = vec![0.0; n * dim];
        for (l, g) in partials {
            loss += l;
            for (a, b) in grad.iter_mut().zip(&g) {
                *a += b;
            }
        }
        (loss, grad)
    }
}

/// Optimises the embedding for an n × n geodesic matrix. `progress(step, loss)` is
/// called every `report_every` steps (and at the end) with the mean BCE.
pub fn optimise(
    geodesic: &[f64],
    n: usize,
    config: &EmbedConfig,
    report_every: usize,
    mut progress: impl FnMut(usize, f64),
) -> Result<Embedding, EmbedError> {
    if geodesic.len() != n * n {
        return Err(EmbedError::Shape { vertices: n, found: geodesic.len() });
    }
    if n < 2 || config.dim == 0 || config.sigma <= 0.0 || config.learning_rate <= 0.0 {
        return Err(EmbedError::Config(format!("{config:?} on {n} vertices")));
    }
    let mut target = Vec::with_capacity(n * (n - 1) / 2);
    let mut row_offset = Vec::with_capacity(n);
    for i in 0..n {
        row_offset.push(target.len());
        for j in i + 1..n {
            let g = geodesic[i * n + j];
            if !g.is_finite() {
                return Err(EmbedError::NotFinite(i, j));
            }
            target.push((-g * g / (2.0 * config.sigma * config.sigma)).exp());
        }
    }
    let problem = Problem { n, dim: config.dim, target: &target, row_offset, chunks: chunk_rows(n) };
    // Mean over ordered pairs: each unordered pair counts twice in numerator and denominator.
    let pairs = (n * (n - 1) / 2) as f64;
    let mut e = normal_init(n * config.dim, config.seed);
    let mut m = vec![0.0; e.len()];
    let mut v = vec![0.0; e.len()];
    let mut history = Vec::new();
    let report_every = report_every.max(1);
    for step in 0..config.steps {
        let report = step % report_every == 0;
        let (loss, grad) = problem.evaluate(&e, report);
        if report {
            let mean = loss / pairs;
            history.push((step, mean));
            progress(step, mean);
        }
        let t = (step + 1) as i32;
        let (c1, c2) = (1.0 - config.beta1.powi(t), 1.0 - config.beta2.powi(t));
        for k in 0..e.len() {
            let g = grad[k] / pairs;
            m[k] = config.beta1 * m[k] + (1.0 - config.beta1) * g;
            v[k] = config.beta2 * v[k] + (1.0 - config.beta2) * g * g;
            e[k] -= config.learning_rate * (m[k] / c1) / ((v[k] / c2).sqrt() + config.epsilon);
        }
    }
    let final_loss = problem.evaluate(&e, true).0 / pairs;
    progress(config.steps, final_loss);
    Ok(Embedding { vertices: n, dim: config.dim, values: e, final_loss, history })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The analytic gradient agrees with central differences of the loss.
    #[test]
    fn gradient_matches_finite_differences() {
        let n = 7;
        let geodesic: Vec<f64> = (0..n * n).map(|k| ((k / n) as f64 - (k % n) as f64).abs() * 0.01).collect();
        let mut target = Vec::new();
        let mut row_offset = Vec::new();
        for i in 0..n {
            row_offset.push(target.len());
            for j in i + 1..n {
                let g: f64 = geodesic[i * n + j];
                target.push((-g * g / (2.0 * 0.01 * 0.01)).exp());
            }
        }
        let problem = Problem { n, dim: 3, target: &target, row_offset, chunks: chunk_rows(n) };
        let e = normal_init(n * 3, 9);
        let (_, grad) = problem.evaluate(&e, true);
        for k in 0..e.len() {
            let h = 1e-6;
            let (mut plus, mut minus) = (e.clone(), e.clone());
            plus[k] += h;
            minus[k] -= h;
            let numeric = (problem.evaluate(&plus, true).0 - problem.evaluate(&minus, true).0) / (2.0 * h);
            assert!((numeric - grad[k]).abs() < 1e-6 * (1.0 + numeric.abs()), "{k}: {numeric} vs {}", grad[k]);
        }
    }

    #[test]
    fn chunks_cover_every_row_once() {
        for n in [2, 3, 17, 778] {
            let chunks = chunk_rows(n);
            assert_eq!(chunks.first().unwrap().0, 0);
            assert_eq!(chunks.last().unwrap().1, n);
            assert!(chunks.windows(2).all(|w| w[0].1 == w[1].0));
            assert!(chunks.len() <= CHUNKS);
        }
    }

    #[test]
    fn normal_init_has_unit_moments() {
        let x = normal_init(100_000, 3);
        let mean = x.iter().sum::<f64>() / x.len() as f64;
        let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / x.len() as f64;
        assert!(mean.abs() < 0.02 && (var - 1.0).abs() < 0.02, "{mean} {var}");
    }
}

/// How well an embedding reproduces the geodesics (the checks of the embedding issue).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Quality {
    /// Spearman rank correlation of ‖E_i − E_j‖ with G_ij over pairs with G < 3σ_g.
    pub spearman_near: f64,
    pub near_pairs: usize,
    /// Largest Φ_emb between two different fingertips.
    pub fingertip_max_phi: f64,
}

/// Average ranks (ties share their mean rank).
fn ranks(values: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..values.len()).collect();
    order.sort_by(|&a, &b| values[a].total_cmp(&values[b]));
    let mut out = vec![0.0; values.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && values[order[j + 1]] == values[order[i]] {
            j += 1;
        }
        let rank = (i + j) as f64 / 2.0;
        for &k in &order[i..=j] {
            out[k] = rank;
        }
        i = j + 1;
    }
    out
}

/// Spearman's rank correlation.
pub fn spearman(x: &[f64], y: &[f64]) -> f64 {
    let (rx, ry) = (ranks(x), ranks(y));
    let n = x.len() as f64;
    let (mx, my) = (rx.iter().sum::<f64>() / n, ry.iter().sum::<f64>() / n);
    let cov: f64 = rx.iter().zip(&ry).map(|(a, b)| (a - mx) * (b - my)).sum();
    let vx: f64 = rx.iter().map(|a| (a - mx) * (a - mx)).sum();
    let vy: f64 = ry.iter().map(|b| (b - my) * (b - my)).sum();
    cov / (vx * vy).sqrt()
}

/// Measures an embedding against the geodesics it was fitted to.
pub fn quality(embedding: &Embedding, geodesic: &[f64], sigma: f64, fingertips: &[usize]) -> Quality {
    let n = embedding.vertices;
    let (mut g, mut d) = (Vec::new(), Vec::new());
    for i in 0..n {
        for j in i + 1..n {
            if geodesic[i * n + j] < 3.0 * sigma {
                g.push(geodesic[i * n + j]);
                d.push(embedding.distance(i, j));
            }
        }
    }
    let mut fingertip_max_phi: f64 = 0.0;
    for (a, &i) in fingertips.iter().enumerate() {
        for &j in &fingertips[a + 1..] {
            fingertip_max_phi = fingertip_max_phi.max((-embedding.distance(i, j)).exp());
        }
    }
    Quality { spearman_near: spearman(&g, &d), near_pairs: g.len(), fingertip_max_phi }
}

/// SHA-256 of the embedding as stored (f32 little-endian, row-major), hex.
pub fn embedding_hash(embedding: &Embedding) -> String {
    use sha2::{Digest, Sha256};
    let mut hasher = Sha256::new();
    hasher.update((embedding.dim as u64).to_le_bytes());
    for v in &embedding.values {
        hasher.update((*v as f32).to_le_bytes());
    }
    hex(&hasher.finalize())
}

/// Writes `hand_embedding.parquet` atomically (temporary name, then rename) and returns
/// the embedding hash recorded in its metadata.
/// `config` is recorded for the geodesic table only (the others are not optimised).
pub fn write_parquet(
    path: &std::path::Path,
    embedding: &Embedding,
    correspondence: Correspondence,
    config: &EmbedConfig,
    hand_model_hash: &str,
) -> Result<String, crate::formats::Error> {
    use arrow_array::{ArrayRef, FixedSizeListArray, Float32Array, RecordBatch, UInt32Array};
    use parquet::arrow::ArrowWriter;
    use parquet::basic::{Compression, ZstdLevel};
    use parquet::file::metadata::KeyValue;
    use parquet::file::properties::WriterProperties;
    use schemas::hand_embedding as table;
    use std::sync::Arc;

    let bad = |e: String| crate::formats::Error::malformed("parquet", e);
    let schema = Arc::new(table::schema(embedding.dim));
    let vertices: ArrayRef = Arc::new(UInt32Array::from_iter_values(0..embedding.vertices as u32));
    let values = Float32Array::from_iter_values(embedding.values.iter().map(|&v| v as f32));
    let item = Arc::new(arrow_schema::Field::new("item", arrow_schema::DataType::Float32, false));
    let list: ArrayRef = Arc::new(
        FixedSizeListArray::try_new(item, embedding.dim as i32, Arc::new(values), None)
            .map_err(|e| bad(e.to_string()))?,
    );
    let batch = RecordBatch::try_new(schema.clone(), vec![vertices, list]).map_err(|e| bad(e.to_string()))?;
    let hash = embedding_hash(embedding);
    let config_json = serde_json::to_string(config).expect("config serialises");
    let mut metadata = vec![
        KeyValue::new(table::META_SCHEMA_VERSION.to_owned(), schemas::SCHEMA_VERSION.to_owned()),
        KeyValue::new(table::META_CORRESPONDENCE.to_owned(), correspondence.name().to_owned()),
        KeyValue::new(table::META_HAND_MODEL_HASH.to_owned(), hand_model_hash.to_owned()),
        KeyValue::new(table::META_EMBEDDING_HASH.to_owned(), hash.clone()),
    ];
    if correspondence.is_geodesic() {
        metadata.insert(1, KeyValue::new(table::META_CONFIG.to_owned(), config_json));
        metadata.insert(3, KeyValue::new(table::META_FINAL_LOSS.to_owned(), format!("{:.9e}", embedding.final_loss)));
    }
    let properties = WriterProperties::builder()
        .set_compression(Compression::ZSTD(ZstdLevel::try_new(3).expect("level 3")))
        .set_created_by(format!("manidext {}", env!("CARGO_PKG_VERSION")))
        .set_key_value_metadata(Some(metadata))
        .build();
    let mut writer = ArrowWriter::try_new(Vec::new(), schema, Some(properties)).map_err(|e| bad(e.to_string()))?;
    writer.write(&batch).map_err(|e| bad(e.to_string()))?;
    let bytes = writer.into_inner().map_err(|e| bad(e.to_string()))?;
    crate::store::write_atomic(path, &bytes)?;
    Ok(hash)
}

/// SHA-256 over a hand template's vertices (f64 LE) and faces (u32 LE), hex: identifies
/// the mesh an embedding belongs to, whatever file layout it was loaded from.
pub fn template_hash(vertices: &[[f64; 3]], faces: &[[u32; 3]]) -> String {
    use sha2::{Digest, Sha256};
    let mut hasher = Sha256::new();
    for v in vertices.iter().flatten() {
        hasher.update(v.to_le_bytes());
    }
    for f in faces.iter().flatten() {
        hasher.update(f.to_le_bytes());
    }
    hex(&hasher.finalize())
}

/// A `hand_embedding.parquet` as read back.
#[derive(Clone, Debug)]
pub struct Stored {
    pub embedding: Embedding,
    /// Files without the key (written before Tab. 3's variants) are geodesic.
    pub correspondence: Correspondence,
    /// The optimisation's settings (geodesic tables only).
    pub config: Option<EmbedConfig>,
    /// The hand template it was made for ([`template_hash`]).
    pub template_hash: String,
}

/// Reads a `hand_embedding.parquet` written by [`write_parquet`].
pub fn read_parquet(path: &std::path::Path) -> Result<Stored, crate::formats::Error> {
    use arrow_array::{Array, FixedSizeListArray, Float32Array};
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    use schemas::hand_embedding as table;
    let bad = |m: String| crate::formats::Error::malformed("hand_embedding", m).in_file(path);
    let file = crate::store::read(path)?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| bad(e.to_string()))?;
    let kv: std::collections::HashMap<String, String> = builder
        .metadata()
        .file_metadata()
        .key_value_metadata()
        .map(|v| v.iter().map(|kv| (kv.key.clone(), kv.value.clone().unwrap_or_default())).collect())
        .unwrap_or_default();
    let correspondence = match kv.get(table::META_CORRESPONDENCE) {
        Some(name) => Correspondence::parse(name).map_err(bad)?,
        None => Correspondence::Geodesic,
    };
    let config: Option<EmbedConfig> = match kv.get(table::META_CONFIG) {
        Some(json) => Some(serde_json::from_str(json).map_err(|e| bad(format!("config metadata: {e}")))?),
        None if correspondence.is_geodesic() => return Err(bad("no config metadata".into())),
        None => None,
    };
    let model_hash = kv.get(table::META_HAND_MODEL_HASH).cloned().ok_or_else(|| bad("no hand-model hash".into()))?;
    let final_loss = kv.get(table::META_FINAL_LOSS).and_then(|v| v.parse().ok()).unwrap_or(f64::NAN);
    let mut values = Vec::new();
    let mut dim = 0;
    for batch in builder.build().map_err(|e| bad(e.to_string()))? {
        let batch = batch.map_err(|e| bad(e.to_string()))?;
        let list = batch.column_by_name(table::EMBEDDING).ok_or_else(|| bad("no embedding column".into()))?;
        let list = list
            .as_any()
            .downcast_ref::<FixedSizeListArray>()
            .ok_or_else(|| bad("embedding is not a fixed-size list".into()))?;
        dim = list.value_length() as usize;
        let v = list
            .values()
            .as_any()
            .downcast_ref::<Float32Array>()
            .ok_or_else(|| bad("embedding values are not f32".into()))?;
        if v.null_count() > 0 {
            return Err(bad("null embedding values".into()));
        }
        values.extend(v.values().iter().map(|&x| f64::from(x)));
    }
    if dim == 0 || values.len() % dim != 0 {
        return Err(bad("empty embedding".into()));
    }
    let vertices = values.len() / dim;
    Ok(Stored {
        embedding: Embedding { vertices, dim, values, final_loss, history: Vec::new() },
        correspondence,
        config,
        template_hash: model_hash,
    })
}
