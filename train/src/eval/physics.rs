//! The two physical consistency scores of CAMS' `metrics.py` (cams-hoi/CAMS 7de3961,
//! `get_phy_score` and `get_art_score`; TRAINING.md, Evaluation), re-implemented on MANO
//! vertices, with their random directions and table samples drawn from a seeded generator
//! (CAMS draws them unseeded; report the mean and spread over a few seeds).
//!
//! Conventions as CAMS codes them: world frame, gravity `(0, 0, −1)` per unit mass, one
//! unit of mass per object vertex, velocities per frame; the table top is the lowest world
//! z of the object at the first frame. An object part's frame is its world pose with the
//! origin at its vertices' mean (the COM). Contacts are the object vertices nearest to the
//! hand vertices that are inside a part or within 2 mm of its surface (CAMS: pysdf SDF >
//! −2 mm, then the SDF's nearest vertex), with the part's vertex normals (area-weighted
//! here; trimesh weights by angle).
//!
//! - **Contact–movement consistency**, frames 1 … T−2: the wrench each part needs (its change
//!   of linear momentum `N·Δv`, of angular momentum `İω + IΔω`, and the support against
//!   gravity `(0, 0, N)`), as non-negative combinations (NNLS) of friction-pyramid rays
//!   (μ = 0.35, 4 rays `−n ± 0.35 t₁`, `−n ± 0.35 t₂`, t₁ = n × rand) at the hand contacts and at
//!   20 random table-top vertices, and, for a two-part object, of equal and opposite forces
//!   between the parts at 11 points of the hinge. A frame passes when the NNLS residual
//!   is below 0.01; the score is the passing share of the T − 2 frames.
//! - **Articulation consistency** (1 for a rigid object), over the frames whose relative
//!   part rotation changes: per part, the torques about the hinge of the hand contacts'
//!   forces (−n), gravity at the COM and 50 random table-top samples (0, 0, 1); a frame
//!   passes when `max torque(part 0)/d̄₀ > 0.3` and `−min torque(part 1)/d̄₁ > 0.3`, d̄ the
//!   mean distance of the part's vertices to the axis.
//!
//! The hinge: CAMS finds it from the first and last frames' part poses; here it is the
//! object's own axis and pivot (`objects.parquet`), oriented as the articulation moves
//! (the sign of the largest change of the angle from the first frame), and spanning the
//! base part's vertices along the axis.

use crate::data::counter_rng;
use crate::data::objects::Object;
use nalgebra::{DMatrix, DVector, Matrix3, Rotation3, Vector3};
use pipeline::datasets::Articulation;
use pipeline::geometry::rng::SplitMix64;
use pipeline::geometry::solid::Solid;
use pipeline::posing::Rigid;

/// Non-negative least squares (Lawson and Hanson's active set method, as scipy's `nnls`):
/// `x ≥ 0` minimising `‖A x − b‖`; returns x and the residual norm.
pub fn nnls(a: &DMatrix<f64>, b: &DVector<f64>) -> (DVector<f64>, f64) {
    let (m, n) = a.shape();
    let tolerance = 10.0 * f64::EPSILON * a.norm() * (m.max(n) as f64);
    let mut x = DVector::zeros(n);
    let mut passive = vec![false; n];
    let solve = |passive: &[bool]| -> DVector<f64> {
        let cols: Vec<usize> = (0..n).filter(|&j| passive[j]).collect();
        let sub = DMatrix::from_fn(m, cols.len(), |r, c| a[(r, cols[c])]);
        let z = sub.svd(true, true).solve(b, 1e-14).unwrap_or_else(|_| DVector::zeros(cols.len()));
        let mut s = DVector::zeros(n);
        for (k, &j) in cols.iter().enumerate() {
            s[j] = z[k];
        }
        s
    };
    for _ in 0..3 * n.max(1) {
        let w = a.transpose() * (b - a * &x);
        let Some(j) = (0..n).filter(|&j| !passive[j] && w[j] > tolerance).max_by(|&p, &q| w[p].total_cmp(&w[q])) else {
            break;
        };
        passive[j] = true;
        loop {
            let s = solve(&passive);
            if (0..n).filter(|&i| passive[i]).all(|i| s[i] > 0.0) {
                x = s;
                break;
            }
            // step back to the boundary and drop the columns that reach zero
            let alpha = (0..n)
                .filter(|&i| passive[i] && s[i] <= 0.0)
                .map(|i| x[i] / (x[i] - s[i]))
                .fold(f64::INFINITY, f64::min);
            x += (s - &x) * alpha;
            for i in 0..n {
                if passive[i] && x[i] <= tolerance {
                    passive[i] = false;
                    x[i] = 0.0;
                }
            }
            if !passive.iter().any(|&p| p) {
                break;
            }
        }
    }
    let residual = (a * &x - b).norm();
    (x, residual)
}

fn uniform3(rng: &mut SplitMix64) -> Vector3<f64> {
    Vector3::from_fn(|_, _| rng.next_53() / (1u64 << 53) as f64)
}

/// One part of the object at one frame, in the world.
struct PartFrame {
    vertices: Vec<Vector3<f64>>,
    normals: Vec<Vector3<f64>>,
    com: Vector3<f64>,
    rotation: Matrix3<f64>,
}

/// The object's parts: vertex ids, faces and local normals (part frame = object frame at
/// articulation 0), and their solids and edge bounds for the contact search.
pub struct Parts<'a> {
    object: &'a Object,
    ids: Vec<Vec<u32>>,
    faces: Vec<Vec<[u32; 3]>>,
    local_normals: Vec<Vec<Vector3<f64>>>,
    inertia: Vec<Matrix3<f64>>,
    hinge: Option<([f64; 3], [f64; 3])>,
}

impl<'a> Parts<'a> {
    pub fn new(object: &'a Object) -> Parts<'a> {
        let model = &object.model;
        let count = model.parts.len();
        let ids: Vec<Vec<u32>> = model.parts.iter().map(|p| p.vertex_ids.clone()).collect();
        let faces: Vec<Vec<[u32; 3]>> = (0..count)
            .map(|p| {
                model.faces.iter().filter(|f| model.part_of_vertex[f[0] as usize] as usize == p).copied().collect()
            })
            .collect();
        let normals = crate::learn::stage2::vertex_normals(&model.vertices, &model.faces);
        let local_normals =
            ids.iter().map(|v| v.iter().map(|&i| Vector3::from(normals[i as usize])).collect()).collect();
        // unit mass per vertex, about the part's COM, in its own frame (CAMS' get_inertia)
        let inertia = ids
            .iter()
            .map(|v| {
                let points: Vec<Vector3<f64>> = v.iter().map(|&i| Vector3::from(model.vertices[i as usize])).collect();
                let com = points.iter().sum::<Vector3<f64>>() / points.len().max(1) as f64;
                let mut m = Matrix3::zeros();
                for p in &points {
                    let d = p - com;
                    m += Matrix3::identity() * d.dot(&d) - d * d.transpose();
                }
                m
            })
            .collect();
        let hinge = match object.articulation {
            Articulation::Revolute { axis, pivot } if count == 2 => Some((axis, pivot)),
            _ => None,
        };
        Parts { object, ids, faces, local_normals, inertia, hinge }
    }

    fn count(&self) -> usize {
        self.ids.len()
    }

    /// Part transforms in the world at a frame: `world ∘ articulation(angle)`.
    fn world(&self, world: &Rigid, angle: f64) -> Vec<Rigid> {
        self.object
            .parts(angle)
            .iter()
            .map(|p| Rigid {
                rotation: world.rotation * p.rotation,
                translation: world.rotation * p.translation + world.translation,
            })
            .collect()
    }

    fn frame(&self, parts: &[Rigid]) -> Vec<PartFrame> {
        (0..self.count())
            .map(|p| {
                let t = &parts[p];
                let vertices: Vec<Vector3<f64>> = self.ids[p]
                    .iter()
                    .map(|&i| t.rotation * Vector3::from(self.object.model.vertices[i as usize]) + t.translation)
                    .collect();
                let com = vertices.iter().sum::<Vector3<f64>>() / vertices.len().max(1) as f64;
                let normals = self.local_normals[p].iter().map(|n| t.rotation * n).collect();
                PartFrame { vertices, normals, com, rotation: t.rotation }
            })
            .collect()
    }

    /// Indices (into part p's vertices) of the contacts of `hand` (world vertices): the
    /// nearest part vertex of every hand vertex inside the part or within 2 mm of it.
    fn contacts(&self, p: usize, transform: &Rigid, hand: &[[f64; 3]], solid: &Solid, longest_edge: f64) -> Vec<usize> {
        let part = &self.object.model.parts[p];
        let mut out = Vec::new();
        for h in hand {
            let local: [f64; 3] = (transform.rotation.transpose() * (Vector3::from(*h) - transform.translation)).into();
            let (k, d2) = part.tree.nearest(&local).expect("a part has vertices");
            let near = d2.sqrt();
            let counts =
                near <= 0.002 || solid.contains(&local) || (near - longest_edge < 0.002 && solid.within(&local, 0.002));
            if counts {
                out.push(k);
            }
        }
        out
    }

    fn solids(&self) -> (Vec<Solid>, Vec<f64>) {
        let rest = self.object.model.vertices.clone();
        let solids = self.faces.iter().map(|f| Solid::new(rest.clone(), f.clone(), 0.005)).collect();
        let edges = self
            .faces
            .iter()
            .map(|faces| {
                faces
                    .iter()
                    .flat_map(|f| {
                        let rest = &rest;
                        (0..3).map(move |k| {
                            let (a, b) = (rest[f[k] as usize], rest[f[(k + 1) % 3] as usize]);
                            ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
                        })
                    })
                    .fold(0.0f64, f64::max)
            })
            .collect();
        (solids, edges)
    }

    /// The hinge in the base part's frame, oriented as the articulation moves, and its
    /// extent over the base part's vertices: the two end points.
    fn hinge_ends(&self, angles: &[f64]) -> Option<(Vector3<f64>, Vector3<f64>)> {
        let (axis, pivot) = self.hinge?;
        let first = angles.first().copied().unwrap_or(0.0);
        let change = angles.iter().map(|a| a - first).fold(0.0f64, |m, d| if d.abs() > m.abs() { d } else { m });
        let axis = Vector3::from(axis).normalize() * if change < 0.0 { -1.0 } else { 1.0 };
        let pivot = Vector3::from(pivot);
        let along: Vec<f64> = self.ids[0]
            .iter()
            .map(|&i| (Vector3::from(self.object.model.vertices[i as usize]) - pivot).dot(&axis))
            .collect();
        let (lo, hi) = along.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &x| (l.min(x), h.max(x)));
        Some((pivot + axis * lo, pivot + axis * hi))
    }
}

fn table_top(parts: &Parts<'_>, world: &Rigid, angle: f64) -> f64 {
    parts
        .frame(&parts.world(world, angle))
        .iter()
        .flat_map(|f| f.vertices.iter().map(|v| v.z))
        .fold(f64::INFINITY, f64::min)
}

/// `count` random picks (with replacement, as CAMS' `randint`) of the part's vertices less
/// than 5 mm above the table top; none when no vertex is that low.
fn table_samples(part: &PartFrame, top: f64, count: usize, rng: &mut SplitMix64) -> Vec<usize> {
    let low: Vec<usize> = (0..part.vertices.len()).filter(|&k| part.vertices[k].z < top + 0.005).collect();
    if low.is_empty() {
        return Vec::new();
    }
    (0..count).map(|_| low[crate::data::uniform(rng, low.len() - 1)]).collect()
}

/// Hand vertices of every frame from the object frame into the world.
fn to_world(world: &[Rigid], hands: &[Vec<[f64; 3]>]) -> Vec<Vec<[f64; 3]>> {
    world.iter().zip(hands).map(|(w, h)| w.apply_all(h)).collect()
}

fn rotvec(m: &Matrix3<f64>) -> Vector3<f64> {
    Rotation3::from_matrix(m).scaled_axis()
}

/// Contact–movement consistency of one sequence: `world` the base part's world pose,
/// `angles` the articulation and `hands` the hand vertices in the object frame (both
/// hands together; prep's and sample's frame) of every frame. None for fewer than three
/// frames.
pub fn contact_movement(
    object: &Object,
    world: &[Rigid],
    angles: &[f64],
    hands: &[Vec<[f64; 3]>],
    seed: u64,
) -> Option<f64> {
    let t_count = world.len();
    if t_count < 3 {
        return None;
    }
    let hands = to_world(world, hands);
    let parts = Parts::new(object);
    let count = parts.count();
    let (solids, edges) = parts.solids();
    let transforms: Vec<Vec<Rigid>> = (0..t_count).map(|t| parts.world(&world[t], angles[t])).collect();
    let frames: Vec<Vec<PartFrame>> = transforms.iter().map(|p| parts.frame(p)).collect();
    // v, w per frame and part: the motion of the COM frame from t to t+1, in the COM frame at t
    let motion = |t: usize, p: usize| -> (Vector3<f64>, Vector3<f64>) {
        let (a, b) = (&frames[t][p], &frames[t + 1][p]);
        (a.rotation.transpose() * (b.com - a.com), rotvec(&(a.rotation.transpose() * b.rotation)))
    };
    let top = table_top(&parts, &world[0], angles[0]);
    let ends = parts.hinge_ends(angles);
    let mut rng = counter_rng(&[seed, 0x7068_7973]);
    let mut passed = 0usize;
    for t in 1..t_count - 1 {
        let s = t - 1; // CAMS' P_[t − 1], L_[t − 1]
        let mut b = DVector::<f64>::zeros(12);
        let mut columns: Vec<[f64; 12]> = Vec::new();
        let coms: Vec<Vector3<f64>> = frames[t].iter().map(|f| f.com).collect();
        for p in 0..count {
            let mass = parts.ids[p].len() as f64;
            let ((v0, w0), (v1, w1)) = (motion(s, p), motion(s + 1, p));
            let (dv, dw) = (v1 - v0, w1 - w0);
            let rt = frames[s][p].rotation;
            let r_dot = (w0.cross_matrix() * rt).transpose();
            let i = rt * parts.inertia[p] * rt.transpose();
            let i_dot = r_dot * parts.inertia[p] * rt.transpose() + rt * parts.inertia[p] * r_dot.transpose();
            let l_dot = i_dot * w0 + i * dw;
            let force = dv * mass + Vector3::new(0.0, 0.0, mass);
            for k in 0..3 {
                b[6 * p + k] += force[k];
                b[6 * p + 3 + k] += l_dot[k];
            }
            let mut push = |f: Vector3<f64>, c: Vector3<f64>| {
                let mut col = [0.0; 12];
                let torque = (c - coms[p]).cross(&f);
                for k in 0..3 {
                    col[6 * p + k] = f[k];
                    col[6 * p + 3 + k] = torque[k];
                }
                columns.push(col);
            };
            for k in parts.contacts(p, &transforms[t][p], &hands[t], &solids[p], edges[p]) {
                let (c, n) = (frames[t][p].vertices[k], frames[t][p].normals[k]);
                let n1 = n.cross(&uniform3(&mut rng)).normalize();
                let n2 = n.cross(&n1);
                for d in [n1 * 0.35, -n1 * 0.35, n2 * 0.35, -n2 * 0.35] {
                    push(-n + d, c);
                }
            }
            for k in table_samples(&frames[t][p], top, 20, &mut rng) {
                let c = frames[t][p].vertices[k];
                let up = Vector3::new(0.0, 0.0, 1.0);
                for d in [Vector3::y() * 0.35, -Vector3::y() * 0.35, Vector3::x() * 0.35, -Vector3::x() * 0.35] {
                    push(up + d, c);
                }
            }
        }
        if let Some((e1, e2)) = ends
            && count == 2
        {
            let base = &transforms[t][0];
            let (a1, a2) = (base.rotation * e1 + base.translation, base.rotation * e2 + base.translation);
            for u in 0..=10 {
                let c = (a1 * u as f64 + a2 * (10 - u) as f64) / 10.0;
                let n = a2 - a1;
                let n1 = n.cross(&uniform3(&mut rng));
                let n2 = n.cross(&n1).normalize();
                let n1 = n1.normalize();
                for f in [n1, -n1, n2, -n2] {
                    let mut col = [0.0; 12];
                    let (t0, t1) = ((c - coms[0]).cross(&f), (c - coms[1]).cross(&(-f)));
                    for k in 0..3 {
                        col[k] = f[k];
                        col[3 + k] = t0[k];
                        col[6 + k] = -f[k];
                        col[9 + k] = t1[k];
                    }
                    columns.push(col);
                }
            }
        }
        if columns.is_empty() {
            columns.push([0.0; 12]);
        }
        let a = DMatrix::from_fn(12, columns.len(), |r, c| columns[c][r]);
        if nnls(&a, &b).1 < 0.01 {
            passed += 1;
        }
    }
    Some(passed as f64 / (t_count - 2) as f64)
}

/// Articulation consistency of one sequence (see the module). 1 for a rigid object; None
/// when the parts never move relative to each other.
pub fn articulation(
    object: &Object,
    world: &[Rigid],
    angles: &[f64],
    hands: &[Vec<[f64; 3]>],
    seed: u64,
) -> Option<f64> {
    let parts = Parts::new(object);
    let Some((e1, e2)) = parts.hinge_ends(angles) else { return Some(1.0) };
    let hands = to_world(world, hands);
    let (solids, edges) = parts.solids();
    let top = table_top(&parts, &world[0], angles[0]);
    let mut rng = counter_rng(&[seed, 0x6172_7469]);
    let (mut total, mut passed) = (0usize, 0usize);
    let relative = |t: usize| -> Matrix3<f64> {
        let p = parts.world(&world[t], angles[t]);
        p[1].rotation * p[0].rotation.transpose()
    };
    for t in 0..world.len().saturating_sub(1) {
        if rotvec(&(relative(t + 1) * relative(t).transpose())).norm() <= 1e-6 {
            continue;
        }
        total += 1;
        let transforms = parts.world(&world[t], angles[t]);
        let frames = parts.frame(&transforms);
        let base = &transforms[0];
        let (a1, a2) = (base.rotation * e1 + base.translation, base.rotation * e2 + base.translation);
        let axis = (a2 - a1).normalize();
        let torque = |c: Vector3<f64>, n: Vector3<f64>| -> f64 {
            let c = (c - a1) - axis * (c - a1).dot(&axis);
            let n = n - axis * n.dot(&axis);
            n.cross(&c).dot(&axis)
        };
        let mut u = [0.0f64; 2];
        for p in 0..2 {
            let f = &frames[p];
            let (mut most, mut least) = (0.0f64, 0.0f64);
            let mut see = |g: f64| {
                most = most.max(g);
                least = least.min(g);
            };
            for k in parts.contacts(p, &transforms[p], &hands[t], &solids[p], edges[p]) {
                see(torque(f.vertices[k], -f.normals[k]));
            }
            see(torque(f.com, Vector3::new(0.0, 0.0, -1.0)));
            for k in table_samples(f, top, 50, &mut rng) {
                see(torque(f.vertices[k], Vector3::new(0.0, 0.0, 1.0)));
            }
            let mean_distance = f
                .vertices
                .iter()
                .map(|v| {
                    let d = (v - a1) - axis * (v - a1).dot(&axis);
                    d.norm()
                })
                .sum::<f64>()
                / f.vertices.len().max(1) as f64;
            u[p] = if p == 0 { most / mean_distance } else { -least / mean_distance };
        }
        if u[0] > 0.3 && u[1] > 0.3 {
            passed += 1;
        }
    }
    (total > 0).then(|| passed as f64 / total as f64)
}
