//! What the contact information (C, E_map) gives per hand vertex and object point: the
//! correspondences j*(i) and weights w_i and the consistency term's i*(j) for maps that come
//! from elsewhere, the check that the embedding's rows are distinct, and P2D(C).

/// `P2D(C) = √(−2σ² ln max(C, 1e−6))`: the distance at which the contact model gives C.
pub fn p2d(c: f32, sigma: f64) -> f32 {
    (-2.0 * sigma * sigma * f64::from(c).max(1e-6).ln()).max(0.0).sqrt() as f32
}

/// Stage 2's correspondences from maps that come from elsewhere (stage 1's samples), by
/// METHOD.md §4's rule: for each hand vertex i, `j*(i) = argmin_j ‖E_i − E_map_j‖` over the
/// object points with `C_j > 0.5` (equal distances to the largest `C_j`, then the lowest j),
/// `w_i = exp(−‖E_i − E_map_{j*}‖) · C_{j*}`; with no point above 0.5 every weight is 0
/// (and j* = 0). `embedding` is E (V × d), `contact` C (P), `embedding_map` E_map (P × d).
pub fn correspondence_from_maps(
    embedding: &[f32],
    dim: usize,
    contact: &[f32],
    embedding_map: &[f32],
) -> (Vec<u16>, Vec<f32>) {
    let v = embedding.len() / dim;
    let mut order: Vec<usize> = (0..contact.len()).filter(|&j| contact[j] > 0.5).collect();
    // tie-break order: a later candidate replaces only at a strictly smaller distance
    order.sort_by(|&a, &b| contact[b].total_cmp(&contact[a]).then(a.cmp(&b)));
    let mut correspondence = vec![0u16; v];
    let mut weight = vec![0f32; v];
    if order.is_empty() {
        return (correspondence, weight);
    }
    for i in 0..v {
        let e = &embedding[i * dim..(i + 1) * dim];
        let mut best = (usize::MAX, f32::INFINITY);
        for &j in &order {
            let m = &embedding_map[j * dim..(j + 1) * dim];
            // the distance rounded to f32 before it is compared, as prep's distance table
            // holds it (`pipeline::stages::labels`): the ground truth's maps give prep's j*
            // and w bit for bit
            let d = e.iter().zip(m).map(|(a, b)| (f64::from(*a) - f64::from(*b)).powi(2)).sum::<f64>().sqrt() as f32;
            if d < best.1 {
                best = (j, d);
            }
        }
        correspondence[i] = best.0 as u16;
        weight[i] = ((-f64::from(best.1)).exp() * f64::from(contact[best.0])) as f32;
    }
    (correspondence, weight)
}

/// `i*(j) = argmin_i ‖E_i − E_map_j‖` for each object point (ties to the lowest i): the
/// hand vertex the consistency loss measures from, for maps that come from elsewhere.
pub fn nearest_embedding(embedding: &[f32], dim: usize, embedding_map: &[f32]) -> Vec<u16> {
    let v = embedding.len() / dim;
    embedding_map
        .chunks_exact(dim)
        .map(|m| {
            let mut best = (0usize, f64::INFINITY);
            for i in 0..v {
                let d: f64 = embedding[i * dim..(i + 1) * dim]
                    .iter()
                    .zip(m)
                    .map(|(a, b)| (f64::from(*a) - f64::from(*b)).powi(2))
                    .sum();
                if d < best.1 {
                    best = (i, d);
                }
            }
            best.0 as u16
        })
        .collect()
}

/// The geodesic embedding's rows are distinct, so that `i*(j) = argmin_i ‖E_i − E_map_j‖`
/// of the ground-truth maps is the shards' `nearest_vertex` (checked when a stage opens
/// geodesic data). The `parts` table repeats a row over each part by definition: there the
/// argmin is the part's vertices, all with the same E, the shards' `nearest_vertex` is one
/// of them (training measures the consistency term from it), and sampling takes the lowest
/// index ([`nearest_embedding`]): the representation cannot say which vertex of the part.
pub fn distinct_rows(embedding: &[f32], dim: usize) -> Result<(), String> {
    let vertices = embedding.len() / dim.max(1);
    let mut rows: Vec<(&[f32], usize)> = (0..vertices).map(|i| (&embedding[i * dim..(i + 1) * dim], i)).collect();
    rows.sort_by(|a, b| {
        a.0.iter()
            .zip(b.0)
            .map(|(x, y)| x.total_cmp(y))
            .find(|o| o.is_ne())
            .unwrap_or(std::cmp::Ordering::Equal)
            .then(a.1.cmp(&b.1))
    });
    for pair in rows.windows(2) {
        if pair[0].0 == pair[1].0 {
            return Err(format!(
                "embedding rows {} and {} are equal: the correspondence is ambiguous",
                pair[0].1, pair[1].1
            ));
        }
    }
    Ok(())
}
