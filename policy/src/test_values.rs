//! Test inputs shared by the row kernels' tests: spread, reproducible values without a random
//! number generator.

/// `n` values in `[-scale, scale]`, a hash of each index and `salt` (the same arguments, the same
/// values).
pub(crate) fn values(n: usize, salt: u32, scale: f32) -> Vec<f32> {
    (0..n as u32)
        .map(|i| {
            let h = (i.wrapping_mul(2_654_435_761) ^ salt.wrapping_mul(40_503)).rotate_left(13);
            ((h % 20_001) as f32 / 10_000.0 - 1.0) * scale
        })
        .collect()
}
