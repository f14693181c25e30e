//! The contact histograms of the AUC: scores binned by label, pooled by adding counts.

/// Counts of contact scores in [0, 1] by bin (1000 bins) for labelled positives and
/// negatives: the ROC AUC, pooled over any number of sequences by adding the counts.
#[derive(Clone, Debug, PartialEq)]
pub struct Histogram {
    pub positive: Vec<u64>,
    pub negative: Vec<u64>,
}

impl Default for Histogram {
    fn default() -> Self {
        Histogram { positive: vec![0; Self::BINS], negative: vec![0; Self::BINS] }
    }
}

impl Histogram {
    pub const BINS: usize = 1000;

    pub fn push(&mut self, score: f32, label: bool) {
        let bin = ((f64::from(score).clamp(0.0, 1.0) * Self::BINS as f64) as usize).min(Self::BINS - 1);
        if label {
            self.positive[bin] += 1;
        } else {
            self.negative[bin] += 1;
        }
    }

    pub fn add(&mut self, o: &Histogram) {
        for (a, b) in self.positive.iter_mut().zip(&o.positive) {
            *a += b;
        }
        for (a, b) in self.negative.iter_mut().zip(&o.negative) {
            *a += b;
        }
    }

    /// P(a positive scores above a negative) + ½ P(the same bin); None without both kinds.
    pub fn auc(&self) -> Option<f64> {
        let (p, n): (u64, u64) = (self.positive.iter().sum(), self.negative.iter().sum());
        if p == 0 || n == 0 {
            return None;
        }
        let mut above = 0u64; // positives in higher bins
        let mut sum = 0.0f64;
        for b in (0..Self::BINS).rev() {
            sum += self.negative[b] as f64 * (above as f64 + 0.5 * self.positive[b] as f64);
            above += self.positive[b];
        }
        Some(sum / (p as f64 * n as f64))
    }
}
