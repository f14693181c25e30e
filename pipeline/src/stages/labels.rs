//! Contact labels (paper §5.2; METHOD.md §4). For each object point `o_q` and hand h
//! (vertices posed in the object frame): the nearest hand vertex, its distance `d`, and
//! the contact probability `C = exp(−d² / 2σ_c²)`. Stage 2's correspondences: for each
//! hand vertex i, `j*(i) = argmin_j ‖E_i − E_map[j]‖` over object points with `C_j > 0.5`
//! (with `E_map[j] = E[nearest_vertex[j]]`; equal distances go to the largest `C_j`, then
//! the lowest j), weight `w_i = exp(−‖E_i − E_map[j*]‖) · C_{j*}`, or weight 0 (and
//! index 0) when no object point is in contact.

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

/// Pairwise embedding distances ‖E_a − E_b‖ (V × V, symmetric bit for bit), computed
/// once per embedding.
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
    hand_labels_with_hint(object_points, hand_vertices, &KdTree::new(hand_vertices), embedding_distance, sigma, None)
}

/// [`hand_labels`] with the search structure given (`tree` holds `hand_vertices`; one
/// frame's tree refitted to the next is exact too, see [`KdTree::refit`]), each search
/// starting from a hinted vertex (the previous frame's answer): the search bound is that
/// vertex's distance, so it prunes early. The result is the same with or without a hint.
pub fn hand_labels_with_hint(
    object_points: &[[f64; 3]],
    hand_vertices: &[[f64; 3]],
    tree: &KdTree,
    embedding_distance: &[f32],
    sigma: f64,
    hint: Option<&[u16]>,
) -> HandLabels {
    let v = hand_vertices.len();
    assert_eq!(tree.len(), v, "the tree holds the hand's vertices");
    let mut nearest_vertex = Vec::with_capacity(object_points.len());
    let mut distance = Vec::with_capacity(object_points.len());
    let mut contact = Vec::with_capacity(object_points.len());
    for (q, o) in object_points.iter().enumerate() {
        let found = match hint.and_then(|h| h.get(q)).map(|&i| i as usize).filter(|&i| i < v) {
            Some(i) => {
                let p = hand_vertices[i];
                let bound = (p[0] - o[0]).powi(2) + (p[1] - o[1]).powi(2) + (p[2] - o[2]).powi(2);
                tree.nearest_within(o, bound * (1.0 + 1e-9) + 1e-18)
            }
            None => tree.nearest(o),
        };
        let (i, d2) = found.expect("hand has vertices");
        let d = d2.sqrt();
        nearest_vertex.push(i as u16);
        distance.push(d as f32);
        contact.push(contact_probability(d, sigma) as f32);
    }
    // Object points in contact, one per distinct nearest hand vertex: the argmin over j
    // depends on j only through nearest_vertex[j], so points sharing a vertex tie, and the
    // tie goes to the largest C_j, then the lowest j (METHOD.md §4).
    let mut best_for_vertex = vec![usize::MAX; v];
    for j in 0..object_points.len() {
        let n = nearest_vertex[j] as usize;
        let held = best_for_vertex[n];
        if contact[j] > 0.5 && (held == usize::MAX || contact[j] > contact[held]) {
            best_for_vertex[n] = j;
        }
    }
    let mut candidates: Vec<(usize, usize)> = // (vertex, object point)
        best_for_vertex.iter().enumerate().filter(|(_, j)| **j != usize::MAX).map(|(n, &j)| (n, j)).collect();
    // in tie-break order, so that only a strictly smaller distance replaces below
    candidates.sort_by(|a, b| contact[b.1].total_cmp(&contact[a.1]).then(a.1.cmp(&b.1)));
    // The distance matrix is symmetric, so candidate n's row holds ‖E_i − E_n‖ for every
    // i contiguously: candidates outside, vertices inside (vectorises).
    let mut best_point = vec![usize::MAX; v];
    let mut best_distance = vec![f32::INFINITY; v];
    for &(n, j) in &candidates {
        let row = &embedding_distance[n * v..(n + 1) * v];
        for ((d, bd), bp) in row.iter().zip(best_distance.iter_mut()).zip(best_point.iter_mut()) {
            if *d < *bd {
                *bd = *d;
                *bp = j;
            }
        }
    }
    let mut correspondence = vec![0u16; v];
    let mut correspondence_weight = vec![0f32; v];
    if !candidates.is_empty() {
        for i in 0..v {
            let j = best_point[i];
            correspondence[i] = j as u16;
            correspondence_weight[i] = ((-f64::from(best_distance[i])).exp() * f64::from(contact[j])) as f32;
        }
    }
    HandLabels { nearest_vertex, distance, contact, correspondence, correspondence_weight }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Hand-made ties (METHOD.md §4): object points sharing a nearest hand vertex, and
    /// hand vertices with equal embeddings, go to the largest contact, then the lowest index.
    #[test]
    fn correspondence_ties_go_to_the_largest_contact_then_the_lowest_index() {
        let sigma = 0.01;
        // three hand vertices on the x axis; vertices 1 and 2 share one embedding value
        let hand = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]];
        let embedding = [0.0, 5.0, 5.0];
        let distances = embedding_distances(&embedding, 3, 1);
        let near = |vertex: usize, d: f64| [hand[vertex][0], d, 0.0];
        let points = [
            near(0, 0.004), // j0: vertex 0, C = exp(-0.08) ≈ 0.923
            near(0, 0.002), // j1: vertex 0, closer: C ≈ 0.980, wins the tie at vertex 0
            near(1, 0.003), // j2: vertex 1, C ≈ 0.956
            near(2, 0.001), // j3: vertex 2, C ≈ 0.995: same embedding as vertex 1, larger C
            near(2, 0.001), // j4: the same as j3: equal C, the lower index (j3) wins
            near(0, 0.05),  // j5: not in contact (C ≈ 4e-6)
        ];
        let l = hand_labels(&points, &hand, &distances, sigma);
        assert_eq!(l.nearest_vertex, vec![0, 0, 1, 2, 2, 0]);
        let c = |d: f64| contact_probability(d, sigma) as f32;
        assert_eq!(l.contact[1], c(0.002));
        // vertex 0: distance 0 to E_map of j0 and j1 (both vertex 0): the larger C, j1
        assert_eq!(l.correspondence[0], 1);
        // vertices 1 and 2: distance 0 to j2 (vertex 1), j3 and j4 (vertex 2): the largest C is
        // j3's = j4's, and j3 is the lower index
        assert_eq!(l.correspondence[1], 3);
        assert_eq!(l.correspondence[2], 3);
        assert_eq!(l.correspondence_weight[0], c(0.002));
        assert_eq!(l.correspondence_weight[2], c(0.001));
        // no point in contact: weight 0 everywhere
        let far = hand_labels(&[near(0, 0.05)], &hand, &distances, sigma);
        assert!(far.correspondence_weight.iter().all(|&w| w == 0.0));
    }
}
