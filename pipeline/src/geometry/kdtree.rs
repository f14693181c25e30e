//! A small static kd-tree for nearest-neighbour queries in 3D. Ties are broken towards
//! the lower point index, so results equal a brute-force `argmin` exactly.
//!
//! The search prunes on each node's bounding box, never on its split plane, so any
//! grouping of the points into nodes gives exact answers; a good grouping only makes it
//! faster. [`KdTree::refit`] uses that for moving point sets (a hand from frame to frame):
//! it keeps one frame's grouping and recomputes the boxes for new positions in O(n),
//! instead of partitioning again.

/// Points are kept in leaf order, each leaf in a block of `LEAF` slots of x, y and z
/// arrays (unused slots hold +∞ and no index), so that a leaf's distances are one
/// fixed-length loop the compiler vectorises.
#[derive(Clone, Debug)]
pub struct KdTree {
    xyz: [Vec<f64>; 3],
    /// Original index of each slot (`u32::MAX` for padding).
    index: Vec<u32>,
    nodes: Vec<Node>,
    len: usize,
}

#[derive(Clone, Copy, Debug)]
struct Node {
    /// Bounding box of the node's points: far queries prune on it, not just on the split.
    lower: [f64; 3],
    upper: [f64; 3],
    kind: Kind,
}

#[derive(Clone, Copy, Debug)]
enum Kind {
    /// The leaf's first slot (a multiple of `LEAF`).
    Leaf {
        start: u32,
    },
    Split {
        left: u32,
        right: u32,
    },
}

fn box_distance2(node: &Node, q: &[f64; 3]) -> f64 {
    let mut d = 0.0;
    for ((lo, hi), x) in node.lower.iter().zip(&node.upper).zip(q) {
        let (below, above) = (lo - x, x - hi);
        let excess = if below > above { below } else { above };
        if excess > 0.0 {
            d += excess * excess;
        }
    }
    d
}

/// Points per leaf (16 measured fastest on the prep benchmark, against 4, 8, 24 and 32).
const LEAF: usize = 16;

#[cfg(test)]
fn dist2(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    let (x, y, z) = (a[0] - b[0], a[1] - b[1], a[2] - b[2]);
    x * x + y * y + z * z
}

/// A leaf: its node, the offset of its items and their count.
type LeafItems = (u32, usize, usize);

/// Builds the subtree of `items` (which start at `offset` in the whole array) in place:
/// median split on the widest axis, index order breaking ties (deterministic), O(n) per
/// level. Leaves are listed for the slot layout.
fn build(nodes: &mut Vec<Node>, leaves: &mut Vec<LeafItems>, items: &mut [([f64; 3], u32)], offset: usize) -> u32 {
    let id = nodes.len() as u32;
    let (lo, hi) = bounds(items.iter().map(|x| x.0));
    let n = items.len();
    if n <= LEAF {
        nodes.push(Node { lower: lo, upper: hi, kind: Kind::Leaf { start: 0 } });
        leaves.push((id, offset, n));
        return id;
    }
    let axis = (0..3).max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b]))).expect("three axes");
    let mid = n / 2;
    items.select_nth_unstable_by(mid, |x, y| x.0[axis].total_cmp(&y.0[axis]).then(x.1.cmp(&y.1)));
    nodes.push(Node { lower: lo, upper: hi, kind: Kind::Split { left: 0, right: 0 } });
    let (left_items, right_items) = items.split_at_mut(mid);
    let left = build(nodes, leaves, left_items, offset);
    let right = build(nodes, leaves, right_items, offset + mid);
    nodes[id as usize].kind = Kind::Split { left, right };
    id
}

/// Lower and upper corners of the points' bounding box.
fn bounds(points: impl Iterator<Item = [f64; 3]>) -> ([f64; 3], [f64; 3]) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    (lo, hi)
}

impl KdTree {
    pub fn new(points: &[[f64; 3]]) -> KdTree {
        let mut items: Vec<([f64; 3], u32)> = points.iter().copied().zip(0..points.len() as u32).collect();
        let mut nodes = Vec::with_capacity(4 * points.len() / LEAF + 1);
        let mut leaves = Vec::with_capacity(2 * points.len() / LEAF + 1);
        if !points.is_empty() {
            build(&mut nodes, &mut leaves, &mut items, 0);
        }
        let slots = leaves.len() * LEAF;
        let mut xyz = [0; 3].map(|_| vec![f64::INFINITY; slots]);
        let mut index = vec![u32::MAX; slots];
        for (block, &(node, offset, count)) in leaves.iter().enumerate() {
            let start = block * LEAF;
            nodes[node as usize].kind = Kind::Leaf { start: start as u32 };
            for (slot, (p, i)) in (start..).zip(&items[offset..offset + count]) {
                for (axis, &x) in xyz.iter_mut().zip(p) {
                    axis[slot] = x;
                }
                index[slot] = *i;
            }
        }
        KdTree { xyz, index, nodes, len: points.len() }
    }

    /// The same tree for new positions of the same points (`points[i]` is point i's new
    /// position): the grouping is kept and every box recomputed. Answers stay exact; they
    /// stay fast while the points move coherently (nearby points stay nearby).
    pub fn refit(&mut self, points: &[[f64; 3]]) {
        assert_eq!(points.len(), self.len, "refit with another number of points");
        for (slot, &i) in self.index.iter().enumerate() {
            // padding slots (index u32::MAX) have no point
            if let Some(p) = points.get(i as usize) {
                for (axis, &x) in self.xyz.iter_mut().zip(p) {
                    axis[slot] = x;
                }
            }
        }
        // children come after their parent (pre-order): in reverse, children are done first
        for id in (0..self.nodes.len()).rev() {
            let (lower, upper) = match self.nodes[id].kind {
                Kind::Leaf { start } => {
                    let slots = (start as usize..start as usize + LEAF).filter(|&k| self.index[k] != u32::MAX);
                    bounds(slots.map(|k| [0, 1, 2].map(|a| self.xyz[a][k])))
                }
                Kind::Split { left, right } => {
                    let (l, r) = (&self.nodes[left as usize], &self.nodes[right as usize]);
                    ([0, 1, 2].map(|a| l.lower[a].min(r.lower[a])), [0, 1, 2].map(|a| l.upper[a].max(r.upper[a])))
                }
            };
            self.nodes[id].lower = lower;
            self.nodes[id].upper = upper;
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Index (into the original slice) and squared distance of the nearest point.
    pub fn nearest(&self, q: &[f64; 3]) -> Option<(usize, f64)> {
        if self.is_empty() {
            return None;
        }
        let mut best = (u32::MAX, f64::INFINITY);
        self.search(0, q, &mut best);
        Some((best.0 as usize, best.1))
    }

    /// The nearest point no farther than `sqrt(bound2)`, if any (ties: lower index).
    pub fn nearest_within(&self, q: &[f64; 3], bound2: f64) -> Option<(usize, f64)> {
        if self.is_empty() {
            return None;
        }
        let mut best = (u32::MAX, bound2);
        self.search(0, q, &mut best);
        (best.0 != u32::MAX).then_some((best.0 as usize, best.1))
    }

    fn search(&self, node: u32, q: &[f64; 3], best: &mut (u32, f64)) {
        match self.nodes[node as usize].kind {
            Kind::Leaf { start } => {
                let start = start as usize;
                let [xs, ys, zs] = [0, 1, 2].map(|a| &self.xyz[a][start..start + LEAF]);
                let index = &self.index[start..start + LEAF];
                // the same sum as a brute-force `(x·x + y·y) + z·z` of the differences
                let mut d2 = [0.0; LEAF];
                for k in 0..LEAF {
                    let (x, y, z) = (xs[k] - q[0], ys[k] - q[1], zs[k] - q[2]);
                    d2[k] = x * x + y * y + z * z;
                }
                for k in 0..LEAF {
                    let d = d2[k];
                    // padding: +∞ never beats a bound, and its index never wins a tie
                    if d < best.1 || (d == best.1 && index[k] < best.0) {
                        *best = (index[k], d);
                    }
                }
            }
            Kind::Split { left, right } => {
                let (dl, dr) =
                    (box_distance2(&self.nodes[left as usize], q), box_distance2(&self.nodes[right as usize], q));
                let ((near, dn), (far, df)) =
                    if dl <= dr { ((left, dl), (right, dr)) } else { ((right, dr), (left, dl)) };
                // `<=` keeps equal-distance points with lower indices reachable
                if dn <= best.1 {
                    self.search(near, q, best);
                }
                if df <= best.1 {
                    self.search(far, q, best);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn equals_brute_force_including_ties() {
        let mut state = 3u64;
        let mut next = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((state >> 40) % 16) as f64 * 0.125 // coarse grid: many exact ties
        };
        let points: Vec<[f64; 3]> = (0..500).map(|_| [next(), next(), next()]).collect();
        let tree = KdTree::new(&points);
        for _ in 0..2000 {
            let q = [next() + 0.0625, next(), next() - 0.0625];
            let (i, d) = tree.nearest(&q).unwrap();
            let (bi, bd) = points
                .iter()
                .enumerate()
                .map(|(k, p)| (k, dist2(p, &q)))
                .fold((usize::MAX, f64::INFINITY), |b, (k, d)| if d < b.1 { (k, d) } else { b });
            assert_eq!((i, d), (bi, bd));
        }
        assert!(KdTree::new(&[]).nearest(&[0.0; 3]).is_none());
        // bounded queries find the same point when it is inside the bound, nothing otherwise
        for _ in 0..500 {
            let q = [next(), next() + 0.03, next()];
            let (i, d) = tree.nearest(&q).unwrap();
            assert_eq!(tree.nearest_within(&q, d * 1.0001 + 1e-12), Some((i, d)));
            assert_eq!(tree.nearest_within(&q, d), Some((i, d)));
            assert_eq!(tree.nearest_within(&q, d * 0.9999), None);
        }
    }

    #[test]
    fn refitted_tree_equals_brute_force_and_a_fresh_tree() {
        let mut rng = crate::geometry::rng::SplitMix64::new(11);
        let mut next = || rng.next_53() / (1u64 << 53) as f64 - 0.5;
        let points: Vec<[f64; 3]> = (0..300).map(|_| [next(), next(), next()]).collect();
        let mut tree = KdTree::new(&points);
        // the same points moved: a smooth warp, then a shuffle that breaks every grouping
        let warped: Vec<[f64; 3]> =
            points.iter().map(|p| [p[0] + 0.3 * p[1].sin(), p[1] * 1.5, p[2] - 0.2 * p[0] * p[0]]).collect();
        let mut shuffled = warped.clone();
        shuffled.reverse();
        for moved in [&warped, &shuffled, &points] {
            tree.refit(moved);
            let fresh = KdTree::new(moved);
            for _ in 0..500 {
                let q = [next() * 1.5, next() * 1.5, next() * 1.5];
                let brute = moved
                    .iter()
                    .enumerate()
                    .map(|(k, p)| (k, dist2(p, &q)))
                    .fold((usize::MAX, f64::INFINITY), |b, (k, d)| if d < b.1 { (k, d) } else { b });
                assert_eq!(tree.nearest(&q), Some(brute));
                assert_eq!(fresh.nearest(&q), Some(brute));
                assert_eq!(tree.nearest_within(&q, brute.1), Some(brute));
            }
        }
    }
}
