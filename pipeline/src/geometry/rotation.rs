//! The 6D rotation representation (METHOD.md, Conventions): the first two columns of R,
//! stored `[c0.x, c0.y, c0.z, c1.x, c1.y, c1.z]`, decoded by Gram–Schmidt.

use nalgebra::{Matrix3, Vector3};

/// `[c0 | c1]` of a rotation matrix.
pub fn encode(r: &Matrix3<f64>) -> [f64; 6] {
    [r[(0, 0)], r[(1, 0)], r[(2, 0)], r[(0, 1)], r[(1, 1)], r[(2, 1)]]
}

/// Gram–Schmidt: `b1 = n(c0)`, `b2 = n(c1 − (b1·c1) b1)`, `b3 = b1 × b2`. Any input
/// whose two vectors are independent gives a rotation; degenerate inputs (zero or
/// parallel vectors) fall back to completing `b1` (or the identity) so that the result
/// is always a rotation.
pub fn decode(v: &[f64; 6]) -> Matrix3<f64> {
    let c0 = Vector3::new(v[0], v[1], v[2]);
    let c1 = Vector3::new(v[3], v[4], v[5]);
    let b1 = c0.try_normalize(1e-12).unwrap_or_else(Vector3::x);
    let b2 = (c1 - b1 * b1.dot(&c1)).try_normalize(1e-12).unwrap_or_else(|| {
        // any unit vector orthogonal to b1
        let helper = if b1.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
        (helper - b1 * b1.dot(&helper)).normalize()
    });
    let b3 = b1.cross(&b2);
    Matrix3::from_columns(&[b1, b2, b3])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hand::rodrigues;

    #[test]
    fn round_trip_and_projection() {
        for r in [[0.1, -0.4, 2.0], [3.0, 0.0, 0.0], [0.0, 0.0, 0.0], [-1.2, 0.7, 0.3]] {
            let rot = rodrigues(r);
            assert!((decode(&encode(&rot)) - rot).norm() < 1e-12);
        }
        // non-orthogonal input → a proper rotation
        for v in [[1.0, 2.0, 0.5, 0.3, -1.0, 4.0], [2.0, 0.0, 0.0, 2.0, 0.0, 0.0], [0.0; 6]] {
            let m = decode(&v);
            assert!((m.transpose() * m - Matrix3::identity()).norm() < 1e-12, "{v:?}");
            assert!((m.determinant() - 1.0).abs() < 1e-12, "{v:?}");
        }
        // the first column keeps the direction of c0
        let m = decode(&[3.0, 0.0, 4.0, 1.0, 1.0, 0.0]);
        assert!((m.column(0) - Vector3::new(0.6, 0.0, 0.8)).norm() < 1e-12);
    }
}
