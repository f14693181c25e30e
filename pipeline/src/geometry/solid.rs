//! Triangle meshes as solids, for the metrics (METHOD.md §7): the inside test by the
//! generalised winding number (Jacobson et al. 2013), voxelisation on a fixed grid, the volume
//! two solids share, and the closing of a mesh's boundary loops (MANO's open wrist).
//!
//! Inside: a point is inside a mesh when the mesh's winding number there, w(p) = Σ Ω_t(p)/4π
//! over its triangles t (Ω_t the signed solid angle t subtends at p), is at least ½ in
//! magnitude. On a closed, consistently oriented mesh w is the integer count of the surface's
//! layers around p: 1 inside a simple solid, 0 outside, 2 where two folds overlap (a posed
//! hand's fingers), so the test is ray parity wherever parity is defined, and right where it
//! is not. On an open mesh (ARCTIC's parts at their seam, a scan with holes) w varies
//! smoothly across the holes and the ½ level set closes them where a person would.
//!
//! Evaluation, exact, with the closing trick of Jacobson et al. §3.3 applied once to the
//! whole mesh (no tree): the mesh M is closed by a cap C, the fan from one apex over M's net boundary edges (turned against
//! them), so that M + C has no boundary. Its winding number is an integer, the signed count
//! of the crossings of the upward ray from p with M + C (+1 where the ray leaves through a
//! face whose normal points up, −1 where it enters), found through the triangles binned by
//! their (x, y) bounds; then w_M(p) = w_{M+C}(p) − w_C(p), with w_C the exact solid-angle sum
//! over the cap's few triangles (none for a closed mesh). Where |w_C| < ½ is certain (p
//! farther from the cap's bounding box than √(area(C)/2π), since Ω_t ≤ area(t)/d²), the
//! integer alone decides.
//!
//! Grid: voxel centres at `(i + ½)·h` on every axis (h = 5 mm for Pen), in the frame the
//! meshes are given in (the object frame), so two solids are voxelised on the same
//! centres. The ray's (x, y) is shifted by a fixed irrational fraction of a nanometre so
//! that it never passes exactly through an edge or a vertex of meshes whose coordinates are
//! round numbers.

use std::collections::BTreeMap;

/// The shift of every ray's (x, y) (metres): keeps rays off edges and vertices.
const JITTER: [f64; 2] = [1.234_567e-9, 2.718_281e-9];

/// A triangle mesh with its triangles (and its cap's) binned by their (x, y) bounds.
#[derive(Clone, Debug)]
pub struct Solid {
    vertices: Vec<[f64; 3]>,
    faces: Vec<[u32; 3]>,
    /// The cap's triangles (indices into `vertices`, the apex last): empty when closed.
    cap: Vec<[u32; 3]>,
    /// The cap's bounding box and area: where its winding number is certainly below ½.
    cap_lower: [f64; 3],
    cap_upper: [f64; 3],
    cap_area: f64,
    pub lower: [f64; 3],
    pub upper: [f64; 3],
    cell: f64,
    /// Per (x, y) cell, the triangles whose bounds touch it: ids below `faces.len()` are the
    /// mesh's, the rest the cap's.
    bins: BTreeMap<(i64, i64), Vec<u32>>,
}

/// The signed crossings of one vertical line with a solid's mesh and cap: (z, ±1), sorted by
/// z; the winding number of M + C at a point of the line is the sum of the signs above it.
pub type Column = Vec<(f64, i32)>;

impl Solid {
    /// `cell`: the bin size in x and y (a few mm for hands and household objects).
    pub fn new(mut vertices: Vec<[f64; 3]>, faces: Vec<[u32; 3]>, cell: f64) -> Solid {
        let mut lower = [f64::INFINITY; 3];
        let mut upper = [f64::NEG_INFINITY; 3];
        for v in &vertices {
            for a in 0..3 {
                lower[a] = lower[a].min(v[a]);
                upper[a] = upper[a].max(v[a]);
            }
        }
        // net boundary: each undirected edge's uses a→b minus b→a
        let mut net: BTreeMap<(u32, u32), i64> = BTreeMap::new();
        for f in &faces {
            for k in 0..3 {
                let (a, b) = (f[k], f[(k + 1) % 3]);
                if a != b {
                    *net.entry((a.min(b), a.max(b))).or_default() += if a < b { 1 } else { -1 };
                }
            }
        }
        let boundary: Vec<(u32, u32)> = net
            .iter()
            .flat_map(|(&(a, b), &n)| {
                let edge = if n > 0 { (a, b) } else { (b, a) };
                std::iter::repeat_n(edge, n.unsigned_abs() as usize)
            })
            .collect();
        let mut cap = Vec::new();
        let (mut cap_lower, mut cap_upper, mut cap_area) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3], 0.0);
        if !boundary.is_empty() {
            // the apex: the mean of the boundary's vertices (any point gives the same w_M; one
            // inside the mesh's box keeps the cap small)
            let mut apex = [0.0; 3];
            for &(a, _) in &boundary {
                for k in 0..3 {
                    apex[k] += vertices[a as usize][k] / boundary.len() as f64;
                }
            }
            let id = vertices.len() as u32;
            vertices.push(apex);
            for &(a, b) in &boundary {
                let t = [b, a, id];
                for &v in &t {
                    for k in 0..3 {
                        cap_lower[k] = cap_lower[k].min(vertices[v as usize][k]);
                        cap_upper[k] = cap_upper[k].max(vertices[v as usize][k]);
                    }
                }
                cap_area += area(t.map(|v| vertices[v as usize]));
                cap.push(t);
            }
        }
        let mut bins: BTreeMap<(i64, i64), Vec<u32>> = BTreeMap::new();
        for (k, f) in faces.iter().chain(&cap).enumerate() {
            let p = f.map(|i| vertices[i as usize]);
            let (x0, x1) = (p[0][0].min(p[1][0]).min(p[2][0]), p[0][0].max(p[1][0]).max(p[2][0]));
            let (y0, y1) = (p[0][1].min(p[1][1]).min(p[2][1]), p[0][1].max(p[1][1]).max(p[2][1]));
            for i in (x0 / cell).floor() as i64..=(x1 / cell).floor() as i64 {
                for j in (y0 / cell).floor() as i64..=(y1 / cell).floor() as i64 {
                    bins.entry((i, j)).or_default().push(k as u32);
                }
            }
        }
        Solid { vertices, faces, cap, cap_lower, cap_upper, cap_area, lower, upper, cell, bins }
    }

    /// Whether the mesh has no boundary (every edge's uses cancel): its winding number is
    /// an integer everywhere off the surface.
    pub fn is_closed(&self) -> bool {
        self.cap.is_empty()
    }

    /// The signed crossings of the vertical line through (x, y) (shifted by the jitter)
    /// with the mesh and its cap, sorted by z.
    pub fn column(&self, x: f64, y: f64) -> Column {
        let (x, y) = (x + JITTER[0], y + JITTER[1]);
        let key = ((x / self.cell).floor() as i64, (y / self.cell).floor() as i64);
        let mut out = Vec::new();
        let Some(ids) = self.bins.get(&key) else { return out };
        for &k in ids {
            let f = self.faces.get(k as usize).unwrap_or_else(|| &self.cap[k as usize - self.faces.len()]);
            let [a, b, c] = f.map(|i| self.vertices[i as usize]);
            // barycentric coordinates of (x, y) in the projected triangle; det is the z of
            // the triangle's normal (b − a) × (c − a)
            let det = (b[1] - c[1]) * (a[0] - c[0]) + (c[0] - b[0]) * (a[1] - c[1]);
            if det == 0.0 {
                continue; // vertical: no crossing
            }
            let l0 = ((b[1] - c[1]) * (x - c[0]) + (c[0] - b[0]) * (y - c[1])) / det;
            let l1 = ((c[1] - a[1]) * (x - c[0]) + (a[0] - c[0]) * (y - c[1])) / det;
            let l2 = 1.0 - l0 - l1;
            if l0 >= 0.0 && l1 >= 0.0 && l2 >= 0.0 {
                out.push((l0 * a[2] + l1 * b[2] + l2 * c[2], if det > 0.0 { 1 } else { -1 }));
            }
        }
        out.sort_by(|p, q| p.0.total_cmp(&q.0).then(p.1.cmp(&q.1)));
        out
    }

    /// The winding number of the cap at `p` (0 for a closed mesh).
    fn cap_winding(&self, p: &[f64; 3]) -> f64 {
        self.cap.iter().map(|t| solid_angle(p, t.map(|i| self.vertices[i as usize]))).sum::<f64>()
            / (4.0 * std::f64::consts::PI)
    }

    /// Inside from the integer winding number of mesh + cap at `p` (`layers`, from its
    /// column): |layers − w_C(p)| ≥ ½, the cap summed only where it could decide.
    fn inside_of(&self, layers: i32, p: &[f64; 3]) -> bool {
        if self.cap.is_empty() {
            return layers != 0;
        }
        let d2: f64 = (0..3).map(|a| (self.cap_lower[a] - p[a]).max(p[a] - self.cap_upper[a]).max(0.0).powi(2)).sum();
        if d2 * 2.0 * std::f64::consts::PI > self.cap_area {
            return layers != 0; // |w_C| < ½: the integer decides
        }
        (f64::from(layers) - self.cap_winding(p)).abs() >= 0.5
    }

    /// The generalised winding number of the mesh at `p`: Σ Ω_t(p)/4π over its triangles
    /// (undefined on the surface itself).
    pub fn winding_number(&self, p: &[f64; 3]) -> f64 {
        f64::from(layers_above(&self.column(p[0], p[1]), p[2])) - self.cap_winding(p)
    }

    /// Whether `p` is inside: |w(p)| ≥ ½. Outside a closed mesh's box w is 0; an open one's
    /// box is no such bound (faces that cover a direction twice), so it is not used there.
    pub fn contains(&self, p: &[f64; 3]) -> bool {
        if self.cap.is_empty() && (0..3).any(|a| p[a] < self.lower[a] || p[a] > self.upper[a]) {
            return false;
        }
        self.inside_of(layers_above(&self.column(p[0], p[1]), p[2]), p)
    }

    /// The distance from `p` to the mesh's surface (the nearest point of any triangle).
    pub fn surface_distance(&self, p: &[f64; 3]) -> f64 {
        self.faces
            .iter()
            .map(|f| point_triangle_distance2(p, f.map(|i| self.vertices[i as usize])))
            .fold(f64::INFINITY, f64::min)
            .sqrt()
    }
}

impl Solid {
    /// Whether some point of the surface lies within `d` of `p`: [`surface_distance`](Self::surface_distance)
    /// `≤ d`, over the triangles binned near `p` only. A point of a triangle within `d` of `p`
    /// has its (x, y) within `d` of `p`'s, and the triangle is in the bin of that (x, y)
    /// (every bin its (x, y) bounds touch), so the bins covering `p ± d` hold every candidate;
    /// their z bounds discard the rest before the exact distance. On real ARCTIC objects
    /// (thousands of triangles) this is what makes the metrics' per-vertex tests affordable.
    pub fn within(&self, p: &[f64; 3], d: f64) -> bool {
        if !d.is_finite() || !p.iter().all(|v| v.is_finite()) {
            return self.surface_distance(p) <= d; // no bins to bound the search by
        }
        if (0..3).any(|a| p[a] < self.lower[a] - d || p[a] > self.upper[a] + d) {
            return false;
        }
        let range = |a: usize| ((p[a] - d) / self.cell).floor() as i64..=((p[a] + d) / self.cell).floor() as i64;
        for i in range(0) {
            for j in range(1) {
                let Some(ids) = self.bins.get(&(i, j)) else { continue };
                for &k in ids {
                    let Some(f) = self.faces.get(k as usize) else { continue }; // the cap's
                    let t = f.map(|v| self.vertices[v as usize]);
                    let (z0, z1) = (t[0][2].min(t[1][2]).min(t[2][2]), t[0][2].max(t[1][2]).max(t[2][2]));
                    if p[2] < z0 - d || p[2] > z1 + d {
                        continue;
                    }
                    if point_triangle_distance2(p, t) <= d * d {
                        return true;
                    }
                }
            }
        }
        false
    }
}

/// Voxels of size `h` whose centres lie inside every one of `all` and inside at least one
/// of `any` (an object of several parts is the union of its parts' solids).
pub fn shared_voxels(all: &[&Solid], any: &[&Solid], h: f64) -> u64 {
    let mut lower = [f64::NEG_INFINITY; 3];
    let mut upper = [f64::INFINITY; 3];
    for s in all {
        for a in 0..3 {
            lower[a] = lower[a].max(s.lower[a]);
            upper[a] = upper[a].min(s.upper[a]);
        }
    }
    let (mut any_lower, mut any_upper) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for s in any {
        for a in 0..3 {
            any_lower[a] = any_lower[a].min(s.lower[a]);
            any_upper[a] = any_upper[a].max(s.upper[a]);
        }
    }
    for a in 0..3 {
        lower[a] = lower[a].max(any_lower[a]);
        upper[a] = upper[a].min(any_upper[a]);
        if lower[a] > upper[a] {
            return 0;
        }
    }
    // centres (i + ½)h within [lower, upper]
    let range = |a: usize| ((lower[a] / h - 0.5).ceil() as i64, (upper[a] / h - 0.5).floor() as i64);
    let ([x0, x1], [y0, y1], [z0, z1]) = ([range(0).0, range(0).1], [range(1).0, range(1).1], [range(2).0, range(2).1]);
    let mut count = 0u64;
    for i in x0..=x1 {
        let x = (i as f64 + 0.5) * h;
        for j in y0..=y1 {
            let y = (j as f64 + 0.5) * h;
            // a line that crosses no triangle of a closed solid is outside it
            let every: Vec<Column> = all.iter().map(|s| s.column(x, y)).collect();
            if every.iter().zip(all).any(|(c, s)| c.is_empty() && s.is_closed()) {
                continue;
            }
            let some: Vec<Column> = any.iter().map(|s| s.column(x, y)).collect();
            for k in z0..=z1 {
                let p = [x, y, (k as f64 + 0.5) * h];
                let inside = |(s, c): (&&Solid, &Column)| s.inside_of(layers_above(c, p[2]), &p);
                if all.iter().zip(&every).all(inside) && any.iter().zip(&some).any(inside) {
                    count += 1;
                }
            }
        }
    }
    count
}

/// The sum of the signs of a column's crossings above `z`: the integer winding number there.
pub fn layers_above(column: &Column, z: f64) -> i32 {
    column.iter().filter(|c| c.0 > z).map(|c| c.1).sum()
}

/// The signed solid angle triangle `t` subtends at `p` (Van Oosterom & Strackee 1983):
/// positive when `p` is behind it, seen against its normal (b − a) × (c − a).
pub fn solid_angle(p: &[f64; 3], t: [[f64; 3]; 3]) -> f64 {
    let [a, b, c] = t.map(|v| [v[0] - p[0], v[1] - p[1], v[2] - p[2]]);
    let norm = |v: [f64; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    let dot = |u: [f64; 3], v: [f64; 3]| u[0] * v[0] + u[1] * v[1] + u[2] * v[2];
    let (la, lb, lc) = (norm(a), norm(b), norm(c));
    let det =
        a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0]) + a[2] * (b[0] * c[1] - b[1] * c[0]);
    let den = la * lb * lc + dot(a, b) * lc + dot(b, c) * la + dot(c, a) * lb;
    2.0 * det.atan2(den)
}

/// The area of triangle `t`.
fn area(t: [[f64; 3]; 3]) -> f64 {
    let (u, w) = ([0, 1, 2].map(|k| t[1][k] - t[0][k]), [0, 1, 2].map(|k| t[2][k] - t[0][k]));
    let n = [u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2], u[0] * w[1] - u[1] * w[0]];
    0.5 * (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt()
}

/// Squared distance from `p` to triangle `t` (Ericson, Real-Time Collision Detection §5.1.5).
pub fn point_triangle_distance2(p: &[f64; 3], t: [[f64; 3]; 3]) -> f64 {
    let sub = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let [a, b, c] = t;
    let (ab, ac, ap) = (sub(b, a), sub(c, a), sub(*p, a));
    let (d1, d2) = (dot(ab, ap), dot(ac, ap));
    let closest = |q: [f64; 3]| {
        let d = sub(*p, q);
        dot(d, d)
    };
    let along = |o: [f64; 3], e: [f64; 3], s: f64| [o[0] + s * e[0], o[1] + s * e[1], o[2] + s * e[2]];
    if d1 <= 0.0 && d2 <= 0.0 {
        return closest(a);
    }
    let bp = sub(*p, b);
    let (d3, d4) = (dot(ab, bp), dot(ac, bp));
    if d3 >= 0.0 && d4 <= d3 {
        return closest(b);
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return closest(along(a, ab, d1 / (d1 - d3)));
    }
    let cp = sub(*p, c);
    let (d5, d6) = (dot(ab, cp), dot(ac, cp));
    if d6 >= 0.0 && d5 <= d6 {
        return closest(c);
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return closest(along(a, ac, d2 / (d2 - d6)));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let bc = sub(c, b);
        return closest(along(b, bc, (d4 - d3) / ((d4 - d3) + (d5 - d6))));
    }
    let denom = 1.0 / (va + vb + vc);
    let (v, w) = (vb * denom, vc * denom);
    closest([a[0] + ab[0] * v + ac[0] * w, a[1] + ab[1] * v + ac[1] * w, a[2] + ab[2] * v + ac[2] * w])
}

/// How a mesh's boundary loops are closed: one new vertex per loop (the centroid of its
/// vertices, appended after the mesh's own) and a fan of faces around it, each oriented
/// against its boundary edge so that the closed mesh stays consistently oriented.
#[derive(Clone, Debug, PartialEq)]
pub struct Closure {
    pub vertices: usize,
    /// Each loop's vertex ids, in boundary order.
    pub loops: Vec<Vec<u32>>,
    /// The mesh's faces and the fans.
    pub faces: Vec<[u32; 3]>,
}

impl Closure {
    /// The loops of the boundary edges (edges of one face) of a consistently oriented mesh.
    pub fn new(vertices: usize, faces: &[[u32; 3]]) -> Result<Closure, String> {
        let mut directed = std::collections::HashSet::new();
        for f in faces {
            for k in 0..3 {
                directed.insert((f[k], f[(k + 1) % 3]));
            }
        }
        // a boundary edge a→b has no b→a; the loop walks from b on
        let mut next: BTreeMap<u32, u32> = BTreeMap::new();
        for &(a, b) in &directed {
            if !directed.contains(&(b, a)) && next.insert(a, b).is_some() {
                return Err(format!("vertex {a} starts two boundary edges: the boundary is not simple loops"));
            }
        }
        let mut loops = Vec::new();
        let mut seen = std::collections::HashSet::new();
        for &start in next.keys() {
            if seen.contains(&start) {
                continue;
            }
            let mut ring = vec![start];
            seen.insert(start);
            let mut at = next[&start];
            while at != start {
                if !seen.insert(at) {
                    return Err(format!("boundary vertex {at} is on two loops"));
                }
                ring.push(at);
                at = *next.get(&at).ok_or_else(|| format!("the boundary stops at vertex {at}"))?;
            }
            loops.push(ring);
        }
        let mut closed = faces.to_vec();
        for (l, ring) in loops.iter().enumerate() {
            let centre = (vertices + l) as u32;
            for k in 0..ring.len() {
                let (a, b) = (ring[k], ring[(k + 1) % ring.len()]);
                closed.push([b, a, centre]);
            }
        }
        Ok(Closure { vertices, loops, faces: closed })
    }

    /// The mesh's vertices and the loops' centroids.
    pub fn close(&self, vertices: &[[f64; 3]]) -> Vec<[f64; 3]> {
        let mut out = vertices.to_vec();
        for ring in &self.loops {
            let mut c = [0.0; 3];
            for &i in ring {
                for a in 0..3 {
                    c[a] += vertices[i as usize][a] / ring.len() as f64;
                }
            }
            out.push(c);
        }
        out
    }
}
