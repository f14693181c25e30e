//! Whole-tensor sums whose bits do not depend on the thread count.
//!
//! burn-flex 0.22.1 with its `rayon` feature sums a contiguous f32 tensor of at least
//! [`FLEX_PARALLEL_SUM`] elements as `par_chunks(65536).map(simd_sum).sum()`
//! (`ops/reduce.rs`, `sum_f32_parallel`): rayon adds the chunk partials along its
//! work-stealing split tree, so the order of the additions, and with it the last bits, can
//! change from one run to the next. `sum_dim` has no parallel path. [`sum`] therefore sums
//! such a tensor as rows of [`ROW`] elements (`sum_dim`, one row after another) and then the
//! row sums (far below the threshold), plus the remainder that does not fill a row: always
//! the same additions in the same order. Below the threshold it is burn's own `sum`, the
//! same bits as before.
//!
//! Every whole-tensor `sum`/`mean` of the training code goes through here:
//! `clippy.toml` disallows `Tensor::sum` and `Tensor::mean` everywhere else, so a new one
//! fails the lint (`cargo clippy --release --workspace --all-targets -- -D warnings`).

use burn::tensor::Tensor;

/// The element count from which burn-flex's f32 `sum()` goes parallel (4 Mi).
pub const FLEX_PARALLEL_SUM: usize = 4 * 1024 * 1024;

/// The row length of the deterministic path (flex's own chunk length).
pub const ROW: usize = 64 * 1024;

/// The sum of every element of `x`, as a one-element tensor, bitwise the same at any
/// thread count.
#[allow(clippy::disallowed_methods)]
pub fn sum<const D: usize>(x: Tensor<D>) -> Tensor<1> {
    let n = x.shape().num_elements();
    if n < FLEX_PARALLEL_SUM {
        return x.sum();
    }
    let flat: Tensor<1> = x.reshape([n]);
    let rows = n / ROW;
    let rest = n % ROW;
    let head = if rest == 0 { flat.clone() } else { flat.clone().narrow(0, 0, rows * ROW) };
    let total = head.reshape([rows, ROW]).sum_dim(1).reshape([rows]).sum();
    if rest == 0 { total } else { total + flat.narrow(0, rows * ROW, rest).sum() }
}

/// The mean of every element of `x`: [`sum`] divided by the count.
pub fn mean<const D: usize>(x: Tensor<D>) -> Tensor<1> {
    let n = x.shape().num_elements();
    sum(x) / n as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, TensorData};

    fn value(t: Tensor<1>) -> f32 {
        t.into_data().try_to_vec::<f32>().unwrap()[0]
    }

    #[test]
    fn large_sums_take_rows_and_the_remainder() {
        let device = Device::flex();
        // ones: every partial is an exact integer below 2^24, so the sum is exactly n
        for n in [FLEX_PARALLEL_SUM, FLEX_PARALLEL_SUM + ROW + 17, 3 * FLEX_PARALLEL_SUM / 2 + 5] {
            let x = Tensor::<2>::ones([1, n], &device);
            assert_eq!(value(sum(x)), n as f32, "n = {n}");
        }
        // below the threshold: burn's own sum
        let x = Tensor::<1>::from_data(TensorData::new(vec![0.5f32, 1.25, -2.0], [3]), &device);
        assert_eq!(value(sum(x)), -0.25);
    }

    #[test]
    fn a_large_sum_has_the_same_bits_at_one_and_two_threads_and_is_accurate() {
        let device = Device::flex();
        let cols = (FLEX_PARALLEL_SUM + 3 * ROW + 1001) / 7;
        let n = 7 * cols;
        // values whose sum is far from exact in f32
        let values: Vec<f32> = (0..n).map(|i| ((i as f64 * 0.618_033_988_75).fract() as f32 - 0.3) * 1.7).collect();
        let exact: f64 = values.iter().map(|&v| f64::from(v)).sum();
        let x = Tensor::<2>::from_data(TensorData::new(values, [7, cols]), &device);
        let at = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| (0..4).map(|_| value(sum(x.clone())).to_bits()).collect::<Vec<_>>())
        };
        let one = at(1);
        assert!(one.iter().all(|&b| b == one[0]));
        assert_eq!(at(2), one, "two threads");
        let got = f64::from(f32::from_bits(one[0]));
        assert!((got - exact).abs() <= 1e-5 * exact.abs().max(1.0) + 1.0, "{got} against {exact}");
        let m = value(mean(x));
        assert!((f64::from(m) - exact / n as f64).abs() < 1e-6, "{m}");
    }
}
