//! A small static kd-tree for nearest-neighbour queries in 3D. Ties are broken towards
//! the lower point index, so results equal a brute-force `argmin` exactly.

/// Points are kept in a permuted copy; leaves hold up to `LEAF` points.
#[derive(Clone, Debug)]
pub struct KdTree {
    points: Vec<[f64; 3]>,
    index: Vec<u32>,
    nodes: Vec<Node>,
}

#[derive(Clone, Copy, Debug)]
enum Node {
    Leaf { start: u32, end: u32 },
    Split { axis: u8, value: f64, left: u32, right: u32 },
}

const LEAF: usize = 8;

fn dist2(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    let (x, y, z) = (a[0] - b[0], a[1] - b[1], a[2] - b[2]);
    x * x + y * y + z * z
}

impl KdTree {
    pub fn new(points: &[[f64; 3]]) -> KdTree {
        let mut tree = KdTree { points: points.to_vec(), index: (0..points.len() as u32).collect(), nodes: Vec::new() };
        if !points.is_empty() {
            tree.build(0, points.len());
        }
        tree
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    fn build(&mut self, start: usize, end: usize) -> u32 {
        let id = self.nodes.len() as u32;
        if end - start <= LEAF {
            self.nodes.push(Node::Leaf { start: start as u32, end: end as u32 });
            return id;
        }
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in &self.points[start..end] {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        let axis = (0..3).max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b]))).expect("three axes");
        let mid = (start + end) / 2;
        // partial sort by the axis (index order breaks ties: deterministic)
        let mut order: Vec<usize> = (start..end).collect();
        order.sort_by(|&x, &y| {
            self.points[x][axis].total_cmp(&self.points[y][axis]).then(self.index[x].cmp(&self.index[y]))
        });
        let points: Vec<[f64; 3]> = order.iter().map(|&k| self.points[k]).collect();
        let index: Vec<u32> = order.iter().map(|&k| self.index[k]).collect();
        self.points[start..end].copy_from_slice(&points);
        self.index[start..end].copy_from_slice(&index);
        let value = self.points[mid][axis];
        self.nodes.push(Node::Split { axis: axis as u8, value, left: 0, right: 0 });
        let left = self.build(start, mid);
        let right = self.build(mid, end);
        self.nodes[id as usize] = Node::Split { axis: axis as u8, value, left, right };
        id
    }

    /// Index (into the original slice) and squared distance of the nearest point.
    pub fn nearest(&self, q: &[f64; 3]) -> Option<(usize, f64)> {
        if self.points.is_empty() {
            return None;
        }
        let mut best = (u32::MAX, f64::INFINITY);
        self.search(0, q, &mut best);
        Some((best.0 as usize, best.1))
    }

    fn search(&self, node: u32, q: &[f64; 3], best: &mut (u32, f64)) {
        match self.nodes[node as usize] {
            Node::Leaf { start, end } => {
                for k in start as usize..end as usize {
                    let d = dist2(&self.points[k], q);
                    if d < best.1 || (d == best.1 && self.index[k] < best.0) {
                        *best = (self.index[k], d);
                    }
                }
            }
            Node::Split { axis, value, left, right } => {
                let delta = q[axis as usize] - value;
                let (near, far) = if delta < 0.0 { (left, right) } else { (right, left) };
                self.search(near, q, best);
                // `<=` keeps equal-distance points with lower indices reachable
                if delta * delta <= best.1 {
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
    }
}
