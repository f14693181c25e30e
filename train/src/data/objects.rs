//! `objects.parquet` read back: each object's template mesh (part frames), its parts and
//! its hinge, posed in the object frame at an articulation angle as prep posed it
//! (`pipeline::datasets::Articulation::parts`).

use crate::data::{DataError, Result};
use arrow_array::{Array, FixedSizeListArray, Float32Array, ListArray, StringArray, UInt8Array, UInt32Array};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use pipeline::datasets::Articulation;
use pipeline::posing::Rigid;
use pipeline::stages::object::ObjectModel;
use schemas::tables::objects;
use std::collections::BTreeMap;
use std::path::Path;

/// One object of a prep output.
#[derive(Clone, Debug)]
pub struct Object {
    pub model: ObjectModel,
    pub articulation: Articulation,
}

impl Object {
    /// Part transforms (object frame ← part frame) at `angle`.
    pub fn parts(&self, angle: f64) -> Vec<Rigid> {
        self.articulation.parts(angle)
    }

    /// The object's vertices in the object frame at `angle`.
    pub fn posed(&self, angle: f64) -> Vec<[f64; 3]> {
        self.model.posed(&self.parts(angle))
    }

    /// `count` points on the surface, area-weighted (a face by its share of the area, a
    /// point uniform in it: barycentric `(1 − √r₁, √r₁(1 − r₂), √r₁ r₂)`), from `seed`: each
    /// a face and its barycentric weights, so that it follows the face's vertices (each
    /// posed by its own part) at every angle.
    pub fn surface_sample(&self, count: usize, seed: u64) -> SurfaceSample {
        let (v, faces) = (&self.model.vertices, &self.model.faces);
        let area = |f: &[u32; 3]| {
            let [a, b, c] = f.map(|i| v[i as usize]);
            let (u, w) = ([0, 1, 2].map(|k| b[k] - a[k]), [0, 1, 2].map(|k| c[k] - a[k]));
            let n = [u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2], u[0] * w[1] - u[1] * w[0]];
            0.5 * (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt()
        };
        let mut cumulative = Vec::with_capacity(faces.len());
        let mut total = 0.0;
        for f in faces {
            total += area(f);
            cumulative.push(total);
        }
        let mut rng = pipeline::geometry::rng::SplitMix64::new(seed);
        let mut u = move || rng.next_53() / (1u64 << 53) as f64;
        let mut samples = Vec::with_capacity(count);
        if total > 0.0 {
            for _ in 0..count {
                let pick = u() * total;
                let k = cumulative.partition_point(|&c| c <= pick).min(faces.len() - 1);
                let (r1, r2) = (u().sqrt(), u());
                samples.push((faces[k], [1.0 - r1, r1 * (1.0 - r2), r1 * r2]));
            }
        }
        SurfaceSample { samples }
    }
}

/// Points on an object's surface ([`Object::surface_sample`]): per point, a face and its
/// barycentric weights.
#[derive(Clone, Debug, PartialEq)]
pub struct SurfaceSample {
    pub samples: Vec<([u32; 3], [f64; 3])>,
}

impl SurfaceSample {
    /// The points in the object frame for the object's `posed` vertices
    /// ([`Object::posed`] at the frame's angle).
    pub fn posed(&self, posed: &[[f64; 3]]) -> Vec<[f64; 3]> {
        self.samples
            .iter()
            .map(|(f, w)| {
                let [a, b, c] = f.map(|i| posed[i as usize]);
                std::array::from_fn(|d| w[0] * a[d] + w[1] * b[d] + w[2] * c[d])
            })
            .collect()
    }
}

fn bad(path: &Path, message: impl Into<String>) -> DataError {
    DataError::Bad { path: path.to_owned(), message: message.into() }
}

fn column<'a, T: 'static>(b: &'a arrow_array::RecordBatch, name: &str, path: &Path) -> Result<&'a T> {
    b.column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<T>())
        .ok_or_else(|| bad(path, format!("column {name} is missing or has another type")))
}

/// Reads `objects.parquet` of a prep output: (dataset, object id) → object. Meshes whose
/// faces name missing vertices, or whose part labels do not cover the vertices, are refused.
pub fn read_objects(dir: &Path) -> Result<BTreeMap<(String, String), Object>> {
    let path = dir.join("objects.parquet");
    let file = pipeline::store::read(&path).map_err(super::store_error(&path))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.build())
        .map_err(|e| bad(&path, e.to_string()))?;
    let mut out = BTreeMap::new();
    for batch in reader {
        let b = batch.map_err(|e| bad(&path, e.to_string()))?;
        let ids = column::<StringArray>(&b, objects::OBJECT_ID, &path)?;
        let datasets = column::<StringArray>(&b, objects::DATASET, &path)?;
        let vertices = column::<ListArray>(&b, objects::VERTICES, &path)?;
        let faces = column::<ListArray>(&b, objects::FACES, &path)?;
        let labels = column::<ListArray>(&b, objects::PART_LABELS, &path)?;
        let axes = column::<FixedSizeListArray>(&b, objects::AXIS, &path)?;
        let pivots = column::<FixedSizeListArray>(&b, objects::PIVOT, &path)?;
        for r in 0..b.num_rows() {
            let name = ids.value(r);
            let at = |m: &str| bad(&path, format!("object {name}: {m}"));
            let v = vertices.value(r);
            let v = v.as_any().downcast_ref::<Float32Array>().ok_or_else(|| at("vertices are not f32"))?;
            if v.len() % 3 != 0 || v.is_empty() {
                return Err(at("vertices are not n × 3"));
            }
            let points: Vec<[f64; 3]> = v.values().chunks_exact(3).map(|p| [p[0], p[1], p[2]].map(f64::from)).collect();
            let f = faces.value(r);
            let f = f.as_any().downcast_ref::<UInt32Array>().ok_or_else(|| at("faces are not u32"))?;
            if f.len() % 3 != 0 || f.values().iter().any(|&i| i as usize >= points.len()) {
                return Err(at("faces are not m × 3 ids of its vertices"));
            }
            let triangles: Vec<[u32; 3]> = f.values().chunks_exact(3).map(|t| [t[0], t[1], t[2]]).collect();
            let l = labels.value(r);
            let l = l.as_any().downcast_ref::<UInt8Array>().ok_or_else(|| at("part labels are not u8"))?;
            if l.len() != points.len() || l.values().iter().any(|&p| p > 1) {
                return Err(at("part labels do not give 0 or 1 for every vertex"));
            }
            let fixed3 = |a: &FixedSizeListArray| -> Option<[f64; 3]> {
                if a.is_null(r) {
                    return None;
                }
                let row = a.value(r);
                let row = row.as_any().downcast_ref::<Float32Array>()?;
                Some([row.value(0), row.value(1), row.value(2)].map(f64::from))
            };
            let (axis, pivot) = (fixed3(axes), fixed3(pivots));
            let mut model = ObjectModel::new(name, points, triangles, l.values().to_vec(), axis);
            model.pivot = pivot.or(model.pivot);
            let articulation = match (axis, model.pivot) {
                (Some(axis), Some(pivot)) if model.parts.len() > 1 => Articulation::Revolute { axis, pivot },
                _ => Articulation::Rigid,
            };
            out.insert((datasets.value(r).to_owned(), name.to_owned()), Object { model, articulation });
        }
    }
    Ok(out)
}
