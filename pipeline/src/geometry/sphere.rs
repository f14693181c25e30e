//! The exact minimum enclosing sphere of a point set (Welzl's algorithm in its
//! incremental move-to-front form, over a deterministically shuffled order).

use nalgebra::{Matrix3, Vector3};

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sphere {
    pub center: Vector3<f64>,
    pub radius: f64,
}

impl Sphere {
    fn contains(&self, p: &Vector3<f64>) -> bool {
        (p - self.center).norm() <= self.radius * (1.0 + 1e-10) + 1e-12
    }

    fn of_one(a: &Vector3<f64>) -> Sphere {
        Sphere { center: *a, radius: 0.0 }
    }

    fn of_two(a: &Vector3<f64>, b: &Vector3<f64>) -> Sphere {
        Sphere { center: (a + b) / 2.0, radius: (a - b).norm() / 2.0 }
    }

    /// Smallest sphere with a, b, c on its surface: the circumcircle's, centre in their
    /// plane. Collinear points fall back to the farthest pair.
    fn of_three(a: &Vector3<f64>, b: &Vector3<f64>, c: &Vector3<f64>) -> Sphere {
        let (u, v) = (b - a, c - a);
        let n = u.cross(&v);
        let n2 = n.norm_squared();
        if n2 <= 1e-24 * (u.norm_squared() * v.norm_squared()).max(1e-300) {
            return [Sphere::of_two(a, b), Sphere::of_two(a, c), Sphere::of_two(b, c)]
                .into_iter()
                .max_by(|x, y| x.radius.total_cmp(&y.radius))
                .expect("three candidates");
        }
        let offset = (n.cross(&u) * v.norm_squared() + v.cross(&n) * u.norm_squared()) / (2.0 * n2);
        Sphere { center: a + offset, radius: offset.norm() }
    }

    /// The circumsphere of a tetrahedron; coplanar points fall back to the smallest
    /// three-point sphere holding the fourth.
    fn of_four(a: &Vector3<f64>, b: &Vector3<f64>, c: &Vector3<f64>, d: &Vector3<f64>) -> Sphere {
        let m = Matrix3::from_rows(&[(b - a).transpose(), (c - a).transpose(), (d - a).transpose()]);
        let rhs = Vector3::new((b - a).norm_squared(), (c - a).norm_squared(), (d - a).norm_squared()) / 2.0;
        let scale = (b - a).norm() * (c - a).norm() * (d - a).norm();
        if m.determinant().abs() > 1e-12 * scale.max(1e-300)
            && let Some(inv) = m.try_inverse()
        {
            let offset = inv * rhs;
            return Sphere { center: a + offset, radius: offset.norm() };
        }
        let points = [a, b, c, d];
        let mut best: Option<Sphere> = None;
        for skip in 0..4 {
            let rest: Vec<&Vector3<f64>> = (0..4).filter(|&k| k != skip).map(|k| points[k]).collect();
            let s = Sphere::of_three(rest[0], rest[1], rest[2]);
            if s.contains(points[skip]) && best.is_none_or(|b| s.radius < b.radius) {
                best = Some(s);
            }
        }
        best.unwrap_or_else(|| Sphere::of_three(a, b, c))
    }
}

/// The minimum enclosing sphere of `points` (empty input: radius 0 at the origin).
pub fn minimum_enclosing_sphere(points: &[[f64; 3]]) -> Sphere {
    minimum_enclosing_sphere_with_hint(points, &[])
}

/// The same sphere, with the points at `first` (a previous frame's support points, say)
/// taken first: when they nearly define the answer, the incremental algorithm seldom
/// restarts. The order changes only the rounding of the result, not the sphere.
pub fn minimum_enclosing_sphere_with_hint(points: &[[f64; 3]], first: &[usize]) -> Sphere {
    let mut p: Vec<Vector3<f64>> = points.iter().map(|&q| Vector3::from(q)).collect();
    if p.is_empty() {
        return Sphere { center: Vector3::zeros(), radius: 0.0 };
    }
    // deterministic Fisher–Yates (expected linear time needs a random order)
    let mut state = 0x2545_F491_4F6C_DD1Du64 ^ p.len() as u64;
    for i in (1..p.len()).rev() {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        p.swap(i, (state % (i as u64 + 1)) as usize);
    }
    let hinted: Vec<Vector3<f64>> =
        first.iter().filter(|&&i| i < points.len()).map(|&i| Vector3::from(points[i])).collect();
    if !hinted.is_empty() {
        let mut front = hinted;
        front.extend(p);
        p = front;
    }
    let mut s = Sphere::of_one(&p[0]);
    for i in 1..p.len() {
        if s.contains(&p[i]) {
            continue;
        }
        s = Sphere::of_one(&p[i]);
        for j in 0..i {
            if s.contains(&p[j]) {
                continue;
            }
            s = Sphere::of_two(&p[i], &p[j]);
            for k in 0..j {
                if s.contains(&p[k]) {
                    continue;
                }
                s = Sphere::of_three(&p[i], &p[j], &p[k]);
                for l in 0..k {
                    if !s.contains(&p[l]) {
                        s = Sphere::of_four(&p[i], &p[j], &p[k], &p[l]);
                    }
                }
            }
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg(state: &mut u64) -> f64 {
        *state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((*state >> 11) as f64) / (1u64 << 53) as f64
    }

    fn check_contains(points: &[[f64; 3]], s: &Sphere) {
        for p in points {
            assert!((Vector3::from(*p) - s.center).norm() <= s.radius * (1.0 + 1e-9) + 1e-12, "{p:?} outside {s:?}");
        }
    }

    #[test]
    fn known_answers() {
        // two points: their midpoint
        let s = minimum_enclosing_sphere(&[[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]]);
        assert!((s.center - Vector3::new(1.0, 0.0, 0.0)).norm() < 1e-12 && (s.radius - 1.0).abs() < 1e-12);
        // acute triangle: the circumcircle (equilateral, side 1: R = 1/√3)
        let h = 3f64.sqrt() / 2.0;
        let s = minimum_enclosing_sphere(&[[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.5, h, 1.0]]);
        assert!((s.radius - 1.0 / 3f64.sqrt()).abs() < 1e-12);
        assert!((s.center - Vector3::new(0.5, h / 3.0, 1.0)).norm() < 1e-12);
        // obtuse triangle: half the longest side
        let s = minimum_enclosing_sphere(&[[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [2.0, 0.5, 0.0]]);
        assert!((s.radius - 2.0).abs() < 1e-12 && (s.center - Vector3::new(2.0, 0.0, 0.0)).norm() < 1e-12);
        // regular simplex: centroid, circumradius √(3/8) for unit edges
        let tet = [[1.0, 1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0]];
        let s = minimum_enclosing_sphere(&tet);
        assert!(s.center.norm() < 1e-12 && (s.radius - 3f64.sqrt()).abs() < 1e-12);
        // points on a sphere including the six axis poles: that sphere
        let (c, r) = (Vector3::new(0.3, -2.0, 5.0), 0.7);
        let mut pts: Vec<[f64; 3]> =
            [[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]
                .iter()
                .map(|d| (c + Vector3::from(*d) * r).into())
                .collect();
        let mut state = 7u64;
        for _ in 0..500 {
            let d = Vector3::new(lcg(&mut state) - 0.5, lcg(&mut state) - 0.5, lcg(&mut state) - 0.5).normalize();
            pts.push((c + d * r).into());
        }
        let s = minimum_enclosing_sphere(&pts);
        assert!((s.center - c).norm() < 1e-9 && (s.radius - r).abs() < 1e-9, "{s:?}");
        check_contains(&pts, &s);
    }

    /// Brute force: the smallest sphere defined by 1–4 of the points that holds them all.
    fn brute(points: &[[f64; 3]]) -> f64 {
        let p: Vec<Vector3<f64>> = points.iter().map(|&q| Vector3::from(q)).collect();
        let n = p.len();
        let mut best = f64::INFINITY;
        let mut consider = |s: Sphere| {
            if p.iter().all(|q| (q - s.center).norm() <= s.radius * (1.0 + 1e-9) + 1e-12) {
                best = best.min(s.radius);
            }
        };
        for a in 0..n {
            for b in a + 1..n {
                consider(Sphere::of_two(&p[a], &p[b]));
                for c in b + 1..n {
                    consider(Sphere::of_three(&p[a], &p[b], &p[c]));
                    for d in c + 1..n {
                        consider(Sphere::of_four(&p[a], &p[b], &p[c], &p[d]));
                    }
                }
            }
        }
        best
    }

    #[test]
    fn matches_brute_force_on_random_sets() {
        let mut state = 99u64;
        for trial in 0..300 {
            let n = 2 + trial % 9;
            let pts: Vec<[f64; 3]> =
                (0..n).map(|_| [lcg(&mut state), lcg(&mut state) * 0.5, lcg(&mut state) * 2.0]).collect();
            let s = minimum_enclosing_sphere(&pts);
            check_contains(&pts, &s);
            let b = brute(&pts);
            assert!((s.radius - b).abs() < 1e-9 * b.max(1.0), "trial {trial}: {} vs brute force {b}", s.radius);
        }
    }
}
