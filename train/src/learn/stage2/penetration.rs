//! The penetration term's points and search: the objects' surface samples posed per frame,
//! the inside test of a hand closed at the wrist and the term of one side's hands (and the
//! vertex normals of a mesh).

use super::Stage2;
use crate::data::objects::Object;
use crate::learn::reduce;
use burn::tensor::{Int, Tensor, TensorData};
use pipeline::geometry::solid::{Closure, Solid};

/// Where a frame's penetration points come from: surface sample `object` at articulation
/// `angle`, in the object frame, or (the world frame) moved into the world by the
/// frame's object pose `v ↦ R v + D`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SurfaceAt {
    pub object: usize,
    pub angle: f64,
    pub pose: Option<([f64; 9], [f64; 3])>,
}

/// Unit area-weighted vertex normals of a mesh (the sum of the adjacent faces' normals,
/// normalised), in f64 on the CPU.
pub fn vertex_normals(vertices: &[[f64; 3]], faces: &[[u32; 3]]) -> Vec<[f64; 3]> {
    let mut sums = vec![[0.0f64; 3]; vertices.len()];
    for f in faces {
        let [a, b, c] = f.map(|i| vertices[i as usize]);
        let (u, w) = ([0, 1, 2].map(|k| b[k] - a[k]), [0, 1, 2].map(|k| c[k] - a[k]));
        let normal = [u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2], u[0] * w[1] - u[1] * w[0]];
        for &i in f {
            for k in 0..3 {
                sums[i as usize][k] += normal[k];
            }
        }
    }
    sums.iter()
        .map(|s| {
            let norm = (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]).sqrt().max(1e-30);
            s.map(|x| x / norm)
        })
        .collect()
}

/// The penetration loss's inside test of one hand (vertices `hand` of the mesh that
/// `closure` closes at the wrist): per point, the nearest hand vertex h_nn (an exact
/// kd-tree search, ties to the lower vertex id) when the point is inside the closed hand by
/// its winding number, the solid Pen voxelises ([`Solid::contains`]); else None.
/// Points outside the hand's bounding box are outside without building the solid.
pub fn inside_points(hand: &[[f64; 3]], closure: &Closure, points: &[[f64; 3]]) -> Vec<Option<usize>> {
    let (lower, upper) = hand.iter().fold(([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]), |(lo, hi), p| {
        (std::array::from_fn(|k| lo[k].min(p[k])), std::array::from_fn(|k| hi[k].max(p[k])))
    });
    let within = |p: &[f64; 3]| (0..3).all(|k| p[k] >= lower[k] && p[k] <= upper[k]);
    if !points.iter().any(within) {
        return vec![None; points.len()];
    }
    let solid = Solid::new(closure.close(hand), closure.faces.clone(), 0.005);
    let inside: Vec<bool> = points.iter().map(|o| within(o) && solid.contains(o)).collect();
    if !inside.contains(&true) {
        return vec![None; points.len()];
    }
    let tree = pipeline::geometry::kdtree::KdTree::new(hand);
    points
        .iter()
        .zip(inside)
        .map(|(o, inside)| inside.then(|| tree.nearest(o).expect("a hand has vertices").0))
        .collect()
}

impl Stage2 {
    /// The objects the penetration term tests hands against: each one's
    /// `surface_points` surface sample, seeded by its (dataset, id).
    pub fn with_objects(mut self, objects: std::collections::BTreeMap<(String, String), Object>) -> Stage2 {
        for ((dataset, id), object) in objects {
            // FNV-1a of "dataset/id": the same points in every run
            let seed = format!("{dataset}/{id}")
                .bytes()
                .fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3));
            let sample = object.surface_sample(self.config.surface_points, seed);
            // a rigid object's points are the same in every frame: posed once
            let rigid = matches!(object.articulation, pipeline::datasets::Articulation::Rigid)
                .then(|| sample.posed(&object.posed(0.0)));
            self.surface_index.insert((dataset, id), self.surfaces.len());
            self.surfaces.push((object, sample, rigid));
        }
        self
    }

    /// Whether the stage has object (`dataset`, `id`)'s surface points.
    pub fn has_object(&self, dataset: &str, id: &str) -> bool {
        self.surface_index.contains_key(&(dataset.to_owned(), id.to_owned()))
    }

    /// The penetration term's points of object (`dataset`, `id`) at articulation `angle`,
    /// in the object frame; None for an object the stage was not given.
    pub fn surface(&self, dataset: &str, id: &str, angle: f64) -> Option<Vec<[f64; 3]>> {
        let &i = self.surface_index.get(&(dataset.to_owned(), id.to_owned()))?;
        Some(self.surface_at(i, angle))
    }

    /// A frame's penetration points ([`SurfaceAt`]).
    pub fn surface_points(&self, at: &SurfaceAt) -> Vec<[f64; 3]> {
        let points = self.surface_at(at.object, at.angle);
        match at.pose {
            None => points,
            Some((r, d)) => points
                .iter()
                .map(|p| std::array::from_fn(|i| r[3 * i] * p[0] + r[3 * i + 1] * p[1] + r[3 * i + 2] * p[2] + d[i]))
                .collect(),
        }
    }

    /// Surface sample `i` at articulation `angle`.
    fn surface_at(&self, i: usize, angle: f64) -> Vec<[f64; 3]> {
        let (object, sample, rigid) = &self.surfaces[i];
        match rigid {
            Some(points) => points.clone(),
            None => sample.posed(&object.posed(angle)),
        }
    }

    /// The penetration of one side's hands `vertices` `[N, 778, 3]` with the object points
    /// `points(k)` of hand k: Σ over the hands of the mean over their inside points
    /// ([`inside_points`]) of `‖o_j − h_nn‖`, and the number of hands with points inside.
    /// The inside tests run on the CPU without gradient, per hand in parallel and in a
    /// fixed order (deterministic); the sum has a gradient through the chosen vertices,
    /// gathered again on the device. Hands with `mask` 0 are skipped.
    pub fn penetration(
        &self,
        vertices: &Tensor<3>,
        points: &(dyn Fn(usize) -> Vec<[f64; 3]> + Sync),
        mask: &Tensor<1>,
        s: usize,
    ) -> (Tensor<1>, usize) {
        use rayon::prelude::*;
        let [n, v, _] = vertices.dims();
        let device = vertices.device();
        let fixed = vertices.clone().detach().reshape([n * v, 3]).into_data().try_to_vec::<f32>().expect("f32");
        let used = mask.clone().into_data().try_to_vec::<f32>().expect("f32");
        let closure = &self.closures[s];
        // per hand: (vertex rows, the inside points, 1/their count)
        let found: Vec<(Vec<i64>, Vec<f32>, f32)> = (0..n)
            .into_par_iter()
            .map(|k| {
                if used[k] == 0.0 {
                    return (Vec::new(), Vec::new(), 0.0);
                }
                let hand: Vec<[f64; 3]> =
                    (0..v).map(|i| [0, 1, 2].map(|c| f64::from(fixed[(k * v + i) * 3 + c]))).collect();
                let frame = points(k);
                let (mut rows, mut inside) = (Vec::new(), Vec::new());
                for (o, nearest) in frame.iter().zip(inside_points(&hand, closure, &frame)) {
                    if let Some(i) = nearest {
                        rows.push((k * v + i) as i64);
                        inside.extend(o.map(|x| x as f32));
                    }
                }
                let share = if rows.is_empty() { 0.0 } else { 1.0 / rows.len() as f32 };
                (rows, inside, share)
            })
            .collect();
        let rows: Vec<i64> = found.iter().flat_map(|f| f.0.iter().copied()).collect();
        let count = rows.len();
        let hands = found.iter().filter(|f| !f.0.is_empty()).count();
        if count == 0 {
            return (Tensor::zeros([1], &device), 0);
        }
        let o: Vec<f32> = found.iter().flat_map(|f| f.1.iter().copied()).collect();
        let shares: Vec<f32> = found.iter().flat_map(|f| std::iter::repeat_n(f.2, f.0.len())).collect();
        let h_nn = vertices
            .clone()
            .reshape([n * v, 3])
            .select(0, Tensor::<1, Int>::from_data(TensorData::new(rows, [count]), &device));
        let o = Tensor::<2>::from_data(TensorData::new(o, [count, 3]), &device);
        let share = Tensor::<1>::from_data(TensorData::new(shares, [count]), &device);
        let distance = ((o - h_nn).powi_scalar(2).sum_dim(1) + 1e-12).sqrt().reshape([count]);
        (reduce::sum(distance * share), hands)
    }
}
