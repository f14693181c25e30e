//! Contact labels (paper §5.2; METHOD.md §4). For each object point `o_q` and hand h
//! (vertices posed in the object frame): the nearest hand vertex, its distance `d`, and
//! the contact probability `C = exp(−d² / 2σ_c²)`. Stage 2's correspondences: for each
//! hand vertex i, `j*(i) = argmin_j ‖E_i − E_map[j]‖` over object points with `C_j > 0.5`
//! (with `E_map[j] = E[nearest_vertex[j]]`), weight `w_i = exp(−‖E_i − E_map[j*]‖) · C_{j*}`,
//! or weight 0 (and index 0) when no object point is in contact.

use crate::geometry::kdtree::KdTree;

/// `exp(−d² / 2σ²)`.
pub fn contact_probability(distance: f64, sigma: f64) -> f64 {
    (-distance * distance / (2.0 * sigma * sigma)).exp()
}

/// The inverse (the paper's P2D): `d = sqrt(−2σ² ln C)`.
pub fn probability_to_distance(probability: f64, sigma: f64) -> f64 {
    (-2.0 * sigma * sigma * probability.ln()).max(0.0).sqrt()
}

/// Labels of one hand at one frame.
#[derive(Clone, Debug, PartialEq)]
pub struct HandLabels {
    /// Per object point: nearest hand vertex, its distance (m), contact probability.
    pub nearest_vertex: Vec<u16>,
    pub distance: Vec<f32>,
    pub contact: Vec<f32>,
    /// Per hand vertex: object point index j* and weight w.
    pub correspondence: Vec<u16>,
    pub correspondence_weight: Vec<f32>,
}

/// Pairwise embedding distances ‖E_a − E_b‖ (V × V), computed once per embedding.
pub fn embedding_distances(values: &[f64], vertices: usize, dim: usize) -> Vec<f32> {
    let mut out = vec![0f32; vertices * vertices];
    for a in 0..vertices {
        for b in 0..vertices {
            let d: f64 = (0..dim).map(|c| (values[a * dim + c] - values[b * dim + c]).powi(2)).sum();
            out[a * vertices + b] = d.sqrt() as f32;
        }
    }
    out
}

/// Labels one hand against the frame's object points.
pub fn hand_labels(
    object_points: &[[f64; 3]],
    hand_vertices: &[[f64; 3]],
    embedding_distance: &[f32],
    sigma: f64,
) -> HandLabels {
    let v = hand_vertices.len();
    let tree = KdTree::new(hand_vertices);
    let mut nearest_vertex = Vec::with_capacity(object_points.len());
    let mut distance = Vec::with_capacity(object_points.len());
    let mut contact = Vec::with_capacity(object_points.len());
    for o in object_points {
        let (i, d2) = tree.nearest(o).expect("hand has vertices");
        let d = d2.sqrt();
        nearest_vertex.push(i as u16);
        distance.push(d as f32);
        contact.push(contact_probability(d, sigma) as f32);
    }
    let touching: Vec<usize> = (0..object_points.len()).filter(|&j| contact[j] > 0.5).collect();
    let mut correspondence = vec![0u16; v];
    let mut correspondence_weight = vec![0f32; v];
    if !touching.is_empty() {
        for i in 0..v {
            let row = &embedding_distance[i * v..(i + 1) * v];
            let (mut best, mut best_d) = (touching[0], f32::INFINITY);
            for &j in &touching {
                let d = row[nearest_vertex[j] as usize];
                if d < best_d {
                    best = j;
                    best_d = d;
                }
            }
            correspondence[i] = best as u16;
            correspondence_weight[i] = ((-f64::from(best_d)).exp() * f64::from(contact[best])) as f32;
        }
    }
    HandLabels { nearest_vertex, distance, contact, correspondence, correspondence_weight }
}
