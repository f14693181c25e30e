//! Exact geodesic distances over a triangle mesh's surface, by window propagation
//! (Chen–Han with the improvements of Xin & Wang's ICH): a *window* is an interval of an
//! edge together with the unfolded position of the (pseudo-)source that reaches it by a
//! straight line across the faces crossed so far. Windows are processed in order of their
//! nearest distance; each crosses one face and leaves at most two children on the
//! face's other edges. Saddle and boundary vertices, where shortest paths may bend,
//! become pseudo-sources. A child window is discarded when an endpoint vertex already
//! offers a shorter route to every point of it (the rule is exact: see `dominated`).
//!
//! All-pairs distances run one source per rayon task, so results do not depend on the
//! thread count. Distances are in the mesh's units.

use nalgebra::{Vector2, Vector3};
use rayon::prelude::*;
use std::cmp::Ordering;
use std::collections::{BinaryHeap, HashMap};

/// Why a mesh cannot be used for geodesics.
#[derive(Debug, thiserror::Error)]
pub enum GeodesicError {
    #[error("edge ({0}, {1}) is shared by more than two faces (non-manifold)")]
    NonManifold(usize, usize),
    #[error("face {0} is degenerate (zero area or repeated vertex)")]
    Degenerate(usize),
    #[error("face {face} uses vertex {vertex}, the mesh has {count}")]
    BadIndex { face: usize, vertex: usize, count: usize },
    #[error("source vertex {0} is outside the mesh")]
    BadSource(usize),
    #[error("window propagation from vertex {0} did not settle within {1} windows")]
    Runaway(usize, usize),
}

#[derive(Clone, Debug)]
struct Edge {
    vertices: [usize; 2],
    faces: [Option<usize>; 2],
    length: f64,
}

/// A triangle mesh prepared for geodesic queries (edge adjacency, saddle vertices).
#[derive(Clone, Debug)]
pub struct Surface {
    positions: Vec<Vector3<f64>>,
    faces: Vec<[usize; 3]>,
    edges: Vec<Edge>,
    /// Edge ids of (t0, t1), (t1, t2), (t2, t0) for each face (t0, t1, t2).
    face_edges: Vec<[usize; 3]>,
    vertex_faces: Vec<Vec<usize>>,
    /// Saddle (angle sum above 2π) or boundary vertices: shortest paths may pass through them.
    pseudo_source: Vec<bool>,
}

/// Windows processed per source before giving up (a safety net, far above real needs).
const MAX_WINDOWS_PER_VERTEX: usize = 20_000;
const EPS: f64 = 1e-12;
/// Vertices whose angle sum is within this of 2π (or above) are pseudo-sources: a shortest
/// path can run straight through a flat vertex, and rounding would otherwise lose it.
const FLAT_TOLERANCE: f64 = 1e-3;

#[derive(Clone, Copy, Debug)]
struct Window {
    /// Edge endpoints in window orientation: `from` at parameter 0, `to` at the edge length.
    from: usize,
    to: usize,
    /// The face the window propagates into.
    face: usize,
    b0: f64,
    b1: f64,
    /// Distances from the pseudo-source to the points at b0 and b1.
    d0: f64,
    d1: f64,
    /// Geodesic distance from the true source to the pseudo-source.
    sigma: f64,
}

#[derive(Clone, Copy, Debug)]
enum Event {
    Window(Window),
    Vertex(usize),
}

struct Queued {
    key: f64,
    order: u64,
    event: Event,
}

impl PartialEq for Queued {
    fn eq(&self, other: &Self) -> bool {
        self.cmp(other) == Ordering::Equal
    }
}
impl Eq for Queued {}
impl PartialOrd for Queued {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Queued {
    /// Min-heap on the key; ties broken by insertion order (determinism).
    fn cmp(&self, other: &Self) -> Ordering {
        other.key.total_cmp(&self.key).then(other.order.cmp(&self.order))
    }
}

/// The pseudo-source in the frame where the window's edge runs from (0,0) to (L,0) and
/// the face it enters lies above: the source is below (y ≤ 0).
fn source_2d(w: &Window) -> Vector2<f64> {
    let span = w.b1 - w.b0;
    let x = if span > EPS { (w.d0 * w.d0 - w.d1 * w.d1 + w.b1 * w.b1 - w.b0 * w.b0) / (2.0 * span) } else { w.b0 };
    let y2 = w.d0 * w.d0 - (x - w.b0) * (x - w.b0);
    Vector2::new(x, -y2.max(0.0).sqrt())
}

/// Distance from `s` to the nearest point of the segment [b0, b1] on the x axis.
fn nearest_on_interval(s: Vector2<f64>, b0: f64, b1: f64) -> f64 {
    let x = s.x.clamp(b0, b1);
    ((s.x - x).powi(2) + s.y * s.y).sqrt()
}

/// Parameter along U→W where the ray from `s` through `p` crosses the segment, clamped.
fn ray_hit(s: Vector2<f64>, p: Vector2<f64>, u: Vector2<f64>, w: Vector2<f64>) -> f64 {
    let d = p - s;
    let e = w - u;
    let denom = d.x * e.y - d.y * e.x;
    if denom.abs() < 1e-300 {
        return 0.0;
    }
    let r = u - s;
    ((r.x * d.y - r.y * d.x) / denom).clamp(0.0, 1.0)
}

impl Surface {
    /// Builds adjacency; fails on non-manifold edges, degenerate faces or bad indices.
    pub fn new(positions: &[[f64; 3]], faces: &[[u32; 3]]) -> Result<Surface, GeodesicError> {
        let positions: Vec<Vector3<f64>> = positions.iter().map(|&p| Vector3::from(p)).collect();
        let count = positions.len();
        let mut edges: Vec<Edge> = Vec::new();
        let mut edge_index = HashMap::new();
        let mut vertex_faces = vec![Vec::new(); count];
        let mut out_faces = Vec::with_capacity(faces.len());
        let mut face_edges = Vec::with_capacity(faces.len());
        for (f, tri) in faces.iter().enumerate() {
            let tri = [tri[0] as usize, tri[1] as usize, tri[2] as usize];
            if let Some(&vertex) = tri.iter().find(|&&v| v >= count) {
                return Err(GeodesicError::BadIndex { face: f, vertex, count });
            }
            let area = (positions[tri[1]] - positions[tri[0]]).cross(&(positions[tri[2]] - positions[tri[0]])).norm();
            if tri[0] == tri[1] || tri[1] == tri[2] || tri[0] == tri[2] || area <= 1e-300 {
                return Err(GeodesicError::Degenerate(f));
            }
            let mut ids = [0usize; 3];
            for k in 0..3 {
                let (a, b) = (tri[k], tri[(k + 1) % 3]);
                let key = (a.min(b), a.max(b));
                let id = *edge_index.entry(key).or_insert_with(|| {
                    edges.push(Edge {
                        vertices: [key.0, key.1],
                        faces: [None, None],
                        length: (positions[a] - positions[b]).norm(),
                    });
                    edges.len() - 1
                });
                let slots = &mut edges[id].faces;
                if slots[0].is_none() {
                    slots[0] = Some(f);
                } else if slots[1].is_none() {
                    slots[1] = Some(f);
                } else {
                    return Err(GeodesicError::NonManifold(key.0, key.1));
                }
                vertex_faces[tri[k]].push(f);
                ids[k] = id;
            }
            out_faces.push(tri);
            face_edges.push(ids);
        }
        let mut angle_sum = vec![0.0f64; count];
        for tri in &out_faces {
            for k in 0..3 {
                let (v, a, b) = (tri[k], tri[(k + 1) % 3], tri[(k + 2) % 3]);
                let (ea, eb) = (positions[a] - positions[v], positions[b] - positions[v]);
                angle_sum[v] += ea.angle(&eb);
            }
        }
        let mut pseudo_source: Vec<bool> =
            angle_sum.iter().map(|&s| s > 2.0 * std::f64::consts::PI - FLAT_TOLERANCE).collect();
        for e in &edges {
            if e.faces[1].is_none() {
                pseudo_source[e.vertices[0]] = true;
                pseudo_source[e.vertices[1]] = true;
            }
        }
        Ok(Surface { positions, faces: out_faces, edges, face_edges, vertex_faces, pseudo_source })
    }

    pub fn vertex_count(&self) -> usize {
        self.positions.len()
    }

    /// The edge (a, b) of `face`.
    fn edge(&self, face: usize, a: usize, b: usize) -> &Edge {
        let tri = &self.faces[face];
        let k = (0..3).find(|&k| (tri[k] == a && tri[(k + 1) % 3] == b) || (tri[k] == b && tri[(k + 1) % 3] == a));
        &self.edges[self.face_edges[face][k.expect("edge of its face")]]
    }

    /// The face across edge (a, b) from `face`, if any.
    fn across(&self, a: usize, b: usize, face: usize) -> Option<usize> {
        self.edge(face, a, b).faces.iter().flatten().copied().find(|&f| f != face)
    }

    fn third(&self, face: usize, a: usize, b: usize) -> usize {
        *self.faces[face].iter().find(|&&v| v != a && v != b).expect("a triangle has a third vertex")
    }

    fn dist(&self, a: usize, b: usize) -> f64 {
        (self.positions[a] - self.positions[b]).norm()
    }

    /// Geodesic distance from `source` to every vertex (infinite where unreachable).
    pub fn distances_from(&self, source: usize) -> Result<Vec<f64>, GeodesicError> {
        if source >= self.vertex_count() {
            return Err(GeodesicError::BadSource(source));
        }
        let mut run =
            Run { surface: self, best: vec![f64::INFINITY; self.vertex_count()], queue: BinaryHeap::new(), order: 0 };
        run.best[source] = 0.0;
        run.push(0.0, Event::Vertex(source));
        let limit = MAX_WINDOWS_PER_VERTEX * self.vertex_count().max(16);
        let mut processed = 0usize;
        while let Some(Queued { key, event, .. }) = run.queue.pop() {
            processed += 1;
            if processed > limit {
                return Err(GeodesicError::Runaway(source, limit));
            }
            match event {
                Event::Vertex(v) => {
                    if key <= run.best[v] + EPS {
                        run.emit_from_vertex(v);
                    }
                }
                Event::Window(w) => run.propagate(&w),
            }
        }
        Ok(run.best)
    }

    /// All-pairs distances, row-major `n × n`, symmetrised (each pair takes the shorter of
    /// its two computed directions: both are lengths of real surface paths).
    pub fn all_pairs(&self) -> Result<Vec<f64>, GeodesicError> {
        let n = self.vertex_count();
        let rows: Vec<Vec<f64>> = (0..n).into_par_iter().map(|s| self.distances_from(s)).collect::<Result<_, _>>()?;
        let mut out = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..n {
                out[i * n + j] = rows[i][j].min(rows[j][i]);
            }
        }
        Ok(out)
    }
}

struct Run<'a> {
    surface: &'a Surface,
    best: Vec<f64>,
    queue: BinaryHeap<Queued>,
    order: u64,
}

impl Run<'_> {
    fn push(&mut self, key: f64, event: Event) {
        self.order += 1;
        self.queue.push(Queued { key, order: self.order, event });
    }

    fn improve(&mut self, v: usize, d: f64) {
        if d < self.best[v] - EPS * d.max(1.0) {
            self.best[v] = d;
            if self.surface.pseudo_source[v] {
                self.push(d, Event::Vertex(v));
            }
        } else if d < self.best[v] {
            self.best[v] = d;
        }
    }

    /// True when every point of the window is reached more cheaply through an endpoint
    /// vertex of its edge. With the source below the edge, `σ + |s q| − (d(from) + q)`
    /// decreases along the edge and `σ + |s q| − (d(to) + L − q)` increases, so checking
    /// the far end for `from` and the near end for `to` decides the whole interval.
    fn dominated(&self, w: &Window, length: f64) -> bool {
        let tol = EPS * (1.0 + w.sigma);
        w.sigma + w.d1 > self.best[w.from] + w.b1 + tol || w.sigma + w.d0 > self.best[w.to] + (length - w.b0) + tol
    }

    /// Queues the window on edge (from, to) entering the face across it from `face`.
    fn add_window(
        &mut self,
        from: usize,
        to: usize,
        came_from: usize,
        interval: (f64, f64),
        distances: (f64, f64),
        sigma: f64,
    ) {
        let length = self.surface.edge(came_from, from, to).length;
        let (b0, b1) = interval;
        if b0 <= EPS * length {
            self.improve(from, sigma + distances.0);
        }
        if b1 >= length * (1.0 - EPS) {
            self.improve(to, sigma + distances.1);
        }
        if b1 - b0 <= EPS * length.max(1e-300) {
            return;
        }
        let Some(face) = self.surface.across(from, to, came_from) else { return };
        let w = Window { from, to, face, b0, b1, d0: distances.0, d1: distances.1, sigma };
        if self.dominated(&w, length) {
            return;
        }
        let key = sigma + nearest_on_interval(source_2d(&w), b0, b1);
        self.push(key, Event::Window(w));
    }

    /// A (pseudo-)source vertex sends a full window over the far edge of each face around it.
    fn emit_from_vertex(&mut self, v: usize) {
        let sigma = self.best[v];
        for &f in &self.surface.vertex_faces[v] {
            let tri = self.surface.faces[f];
            let k = tri.iter().position(|&x| x == v).expect("vertex of its face");
            let (a, b) = (tri[(k + 1) % 3], tri[(k + 2) % 3]);
            let (da, db) = (self.surface.dist(v, a), self.surface.dist(v, b));
            self.improve(a, sigma + da);
            self.improve(b, sigma + db);
            let length = self.surface.edge(f, a, b).length;
            self.add_window(a, b, f, (0.0, length), (da, db), sigma);
        }
    }

    /// Carries a window across its face onto the face's other two edges.
    fn propagate(&mut self, w: &Window) {
        let s = self.surface;
        let length = s.edge(w.face, w.from, w.to).length;
        if self.dominated(w, length) {
            return;
        }
        let c = s.third(w.face, w.from, w.to);
        let (l0, l1) = (s.dist(w.from, c), s.dist(w.to, c));
        let cx = (length * length + l0 * l0 - l1 * l1) / (2.0 * length);
        let cy = (l0 * l0 - cx * cx).max(0.0).sqrt();
        let (p_from, p_to, p_c) = (Vector2::new(0.0, 0.0), Vector2::new(length, 0.0), Vector2::new(cx, cy));
        let src = source_2d(w);
        let (q0, q1) = (Vector2::new(w.b0, 0.0), Vector2::new(w.b1, 0.0));
        // where the line from the source through C meets the edge
        let x_c = if cy - src.y > 1e-300 { src.x + (cx - src.x) * (-src.y) / (cy - src.y) } else { cx };
        let on_left = |t: f64| p_from + (p_c - p_from) * t; // from → c
        let on_right = |t: f64| p_c + (p_to - p_c) * t; // c → to
        if w.b1 <= x_c {
            // the whole beam leaves through edge from → c
            let (t0, t1) = (ray_hit(src, q0, p_from, p_c), ray_hit(src, q1, p_from, p_c));
            let (a, b) = (on_left(t0), on_left(t1));
            self.add_window(w.from, c, w.face, (t0 * l0, t1 * l0), ((a - src).norm(), (b - src).norm()), w.sigma);
        } else if w.b0 >= x_c {
            // the whole beam leaves through edge c → to
            let (t0, t1) = (ray_hit(src, q0, p_c, p_to), ray_hit(src, q1, p_c, p_to));
            let (a, b) = (on_right(t0), on_right(t1));
            self.add_window(c, w.to, w.face, (t0 * l1, t1 * l1), ((a - src).norm(), (b - src).norm()), w.sigma);
        } else {
            // the beam covers C: both edges get a child, C a distance
            let dc = (p_c - src).norm();
            self.improve(c, w.sigma + dc);
            let t0 = ray_hit(src, q0, p_from, p_c);
            let a = on_left(t0);
            self.add_window(w.from, c, w.face, (t0 * l0, l0), ((a - src).norm(), dc), w.sigma);
            let t1 = ray_hit(src, q1, p_c, p_to);
            let b = on_right(t1);
            self.add_window(c, w.to, w.face, (0.0, t1 * l1), (dc, (b - src).norm()), w.sigma);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn source_reconstruction_round_trips() {
        let s = Vector2::new(0.3, -0.7);
        let (b0, b1) = (0.1, 0.9);
        let w = Window {
            from: 0,
            to: 1,
            face: 0,
            b0,
            b1,
            d0: (s - Vector2::new(b0, 0.0)).norm(),
            d1: (s - Vector2::new(b1, 0.0)).norm(),
            sigma: 0.0,
        };
        assert!((source_2d(&w) - s).norm() < 1e-12);
    }
}
