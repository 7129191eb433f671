//! Exact Euclidean distance transform on an anisotropic voxel grid (Felzenszwalb–Huttenlocher).
//!
//! The squared distance from every voxel centre to the nearest foreground voxel centre is the
//! lower envelope of parabolas, computed exactly by three separable 1D passes (x, then y, then z)
//! in physical units (mm), so anisotropic spacing is exact too. Reference: P. F. Felzenszwalb and
//! D. P. Huttenlocher, "Distance Transforms of Sampled Functions", Theory of Computing 8 (2012).

/// The squared distance (mm²) stored for a voxel with no foreground voxel on the grid.
pub const NO_FOREGROUND: f64 = f64::INFINITY;

/// Squared Euclidean distance (mm²) from each voxel centre to the nearest `true` voxel centre of
/// `mask` (`x` fastest, `mask[(k * ny + j) * nx + i]`); [`NO_FOREGROUND`] everywhere when the
/// mask is empty. Foreground voxels get 0.
///
/// # Panics
/// If `mask.len()` is not `nx * ny * nz`.
#[must_use]
pub fn squared_edt(mask: &[bool], dims: [usize; 3], spacing: [f64; 3]) -> Vec<f64> {
    let [nx, ny, nz] = dims;
    assert_eq!(mask.len(), nx * ny * nz, "mask size does not match the grid");
    let mut d: Vec<f64> = mask.iter().map(|&b| if b { 0.0 } else { NO_FOREGROUND }).collect();
    let n_max = nx.max(ny).max(nz);
    let mut f = vec![0.0; n_max];
    let mut out = vec![0.0; n_max];
    let mut v = vec![0usize; n_max];
    let mut z = vec![0.0; n_max + 1];
    let strides = [1, nx, nx * ny];
    for axis in 0..3 {
        let n = dims[axis];
        let stride = strides[axis];
        // Every line along `axis`: iterate over the other two indices.
        let (a_n, b_n, a_stride, b_stride) = match axis {
            0 => (ny, nz, nx, nx * ny),
            1 => (nx, nz, 1, nx * ny),
            _ => (nx, ny, 1, nx),
        };
        for b in 0..b_n {
            for a in 0..a_n {
                let base = a * a_stride + b * b_stride;
                for q in 0..n {
                    f[q] = d[base + q * stride];
                }
                dt_1d(&f[..n], spacing[axis], &mut out[..n], &mut v, &mut z);
                for q in 0..n {
                    d[base + q * stride] = out[q];
                }
            }
        }
    }
    d
}

/// 1D squared distance transform of the sampled function `f` at positions `q · s`:
/// `out[p] = min_q ((p − q) s)² + f[q]`, infinite values of `f` ignored.
fn dt_1d(f: &[f64], s: f64, out: &mut [f64], v: &mut [usize], z: &mut [f64]) {
    let n = f.len();
    let mut k: usize = 0;
    let mut any = false;
    for q in 0..n {
        if !f[q].is_finite() {
            continue;
        }
        if !any {
            v[0] = q;
            z[0] = f64::NEG_INFINITY;
            z[1] = f64::INFINITY;
            any = true;
            continue;
        }
        let xq = q as f64 * s;
        loop {
            let p = v[k];
            let xp = p as f64 * s;
            let cross = ((f[q] + xq * xq) - (f[p] + xp * xp)) / (2.0 * (xq - xp));
            if cross <= z[k] && k > 0 {
                k -= 1;
                continue;
            }
            if cross <= z[k] {
                // k == 0 and the new parabola dominates everywhere.
                v[0] = q;
                z[0] = f64::NEG_INFINITY;
                z[1] = f64::INFINITY;
                break;
            }
            k += 1;
            v[k] = q;
            z[k] = cross;
            z[k + 1] = f64::INFINITY;
            break;
        }
    }
    if !any {
        out.iter_mut().for_each(|o| *o = NO_FOREGROUND);
        return;
    }
    let mut k = 0;
    for (q, o) in out.iter_mut().enumerate() {
        let xq = q as f64 * s;
        while z[k + 1] < xq {
            k += 1;
        }
        let xv = v[k] as f64 * s;
        *o = (xq - xv) * (xq - xv) + f[v[k]];
    }
}

#[cfg(test)]
mod tests {
    use super::{NO_FOREGROUND, squared_edt};

    /// Brute force reference.
    fn brute(mask: &[bool], dims: [usize; 3], s: [f64; 3]) -> Vec<f64> {
        let [nx, ny, nz] = dims;
        let fg: Vec<[f64; 3]> = (0..mask.len())
            .filter(|&i| mask[i])
            .map(|i| {
                [
                    (i % nx) as f64 * s[0],
                    ((i / nx) % ny) as f64 * s[1],
                    (i / (nx * ny)) as f64 * s[2],
                ]
            })
            .collect();
        (0..nx * ny * nz)
            .map(|i| {
                let p = [
                    (i % nx) as f64 * s[0],
                    ((i / nx) % ny) as f64 * s[1],
                    (i / (nx * ny)) as f64 * s[2],
                ];
                fg.iter()
                    .map(|q| (0..3).map(|a| (p[a] - q[a]).powi(2)).sum::<f64>())
                    .fold(NO_FOREGROUND, f64::min)
            })
            .collect()
    }

    #[test]
    fn matches_brute_force_on_anisotropic_grid() {
        let dims = [13, 9, 7];
        let s = [0.8, 1.3, 2.5];
        // A deterministic scattered mask (a linear congruential sequence).
        let mut x: u64 = 12345;
        let mask: Vec<bool> = (0..dims[0] * dims[1] * dims[2])
            .map(|_| {
                x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                (x >> 33).is_multiple_of(23)
            })
            .collect();
        assert!(mask.iter().filter(|b| **b).count() > 5);
        let fast = squared_edt(&mask, dims, s);
        let slow = brute(&mask, dims, s);
        for (a, b) in fast.iter().zip(&slow) {
            assert!((a - b).abs() < 1e-9, "{a} vs {b}");
        }
    }

    #[test]
    fn single_voxel_and_empty_masks() {
        let dims = [5, 4, 3];
        let s = [1.0, 2.0, 3.0];
        let mut mask = vec![false; 60];
        assert!(squared_edt(&mask, dims, s).iter().all(|d| d.is_infinite()));
        mask[0] = true;
        let d = squared_edt(&mask, dims, s);
        // Voxel (4, 3, 2): (4·1)² + (3·2)² + (2·3)² = 16 + 36 + 36.
        assert!((d[59] - 88.0).abs() < 1e-12);
    }
}
