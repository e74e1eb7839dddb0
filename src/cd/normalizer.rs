//! CleanDiffuser's dataset normalisers (`utils/normalizers.py`), for
//! callers that step environments in their own units. Upstream keeps them
//! out of every checkpoint and recomputes them from the data set at start;
//! export their statistics (`normalizer.mean`, `.std`, `.min`, `.max`) with
//! the weights and build them here. Arithmetic is float32 in upstream's
//! (NumPy's) order, so results match it bitwise on float32 data (upstream's
//! pipelines normalise gym's float64 observations in float64: about 1 ulp
//! apart once cast).

use crate::error::{show, Error, Result};

#[derive(Clone, Debug, Default, PartialEq)]
pub enum CdNormalizer {
    /// `EmptyNormalizer`: values pass unchanged.
    #[default]
    Empty,
    /// `GaussianNormalizer`: `(x - mean) / std`, a std of 0 taken as 1.
    Gaussian { mean: Vec<f32>, std: Vec<f32> },
    /// `MinMaxNormalizer`: `2 (x - min) / range - 1` to [-1, 1], times a
    /// mask that zeroes dimensions whose max equals their min.
    MinMax { min: Vec<f32>, max: Vec<f32> },
}

/// `Err` unless `v` (statistic `name`) is all finite.
fn finite_stat(name: &str, v: &[f32]) -> Result<()> {
    match v.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(i) => Err(Error::option(
            name,
            format!("[{i}] is {}: expected finite statistics", show(v[i])),
        )),
    }
}

fn same_len(a: (&str, &[f32]), b: (&str, &[f32])) -> Result<()> {
    if a.1.len() != b.1.len() || a.1.is_empty() {
        return Err(Error::option(
            a.0,
            format!(
                "has {} values and {} has {}: expected one of each per dimension",
                a.1.len(),
                b.0,
                b.1.len()
            ),
        ));
    }
    Ok(())
}

impl CdNormalizer {
    /// A `GaussianNormalizer` from its per-dimension `mean` and `std` (ddof
    /// 0, as `np.std`); a std of 0 becomes 1, as upstream's constructor does.
    pub fn gaussian(mean: Vec<f32>, std: Vec<f32>) -> Result<Self> {
        same_len(("mean", &mean), ("std", &std))?;
        finite_stat("mean", &mean)?;
        finite_stat("std", &std)?;
        if let Some(i) = std.iter().position(|&s| s < 0.0) {
            return Err(Error::option(
                "std",
                format!(
                    "[{i}] is {}: a standard deviation cannot be negative",
                    std[i]
                ),
            ));
        }
        let std = std
            .iter()
            .map(|&s| if s == 0.0 { 1.0 } else { s })
            .collect();
        Ok(CdNormalizer::Gaussian { mean, std })
    }

    /// A `MinMaxNormalizer` from the per-dimension `min` and `max`.
    pub fn min_max(min: Vec<f32>, max: Vec<f32>) -> Result<Self> {
        same_len(("min", &min), ("max", &max))?;
        finite_stat("min", &min)?;
        finite_stat("max", &max)?;
        if let Some(i) = (0..min.len()).find(|&i| min[i] > max[i] || !(max[i] - min[i]).is_finite())
        {
            return Err(Error::option(
                "min",
                format!(
                    "[{i}] is {} against max {}: expected min <= max with a finite range",
                    show(min[i]),
                    show(max[i])
                ),
            ));
        }
        Ok(CdNormalizer::MinMax { min, max })
    }

    /// Values per dimension group (the last axis), or None for `Empty`.
    pub fn dim(&self) -> Option<usize> {
        match self {
            CdNormalizer::Empty => None,
            CdNormalizer::Gaussian { mean, .. } => Some(mean.len()),
            CdNormalizer::MinMax { min, .. } => Some(min.len()),
        }
    }

    /// `normalize`: `x` holds whole rows of [`Self::dim`] values.
    pub fn normalize(&self, x: &[f32]) -> Vec<f32> {
        match self {
            CdNormalizer::Empty => x.to_vec(),
            CdNormalizer::Gaussian { mean, std } => {
                let d = mean.len();
                (x.iter().enumerate())
                    .map(|(i, &v)| (v - mean[i % d]) / std[i % d])
                    .collect()
            }
            CdNormalizer::MinMax { min, max } => {
                let d = min.len();
                (x.iter().enumerate())
                    .map(|(i, &v)| {
                        let (range, mask) = range_mask(min[i % d], max[i % d]);
                        ((v - min[i % d]) / range * 2.0 - 1.0) * mask
                    })
                    .collect()
            }
        }
    }

    /// `unnormalize`, the inverse of [`Self::normalize`] (a masked
    /// dimension comes back as its min).
    pub fn unnormalize(&self, x: &[f32]) -> Vec<f32> {
        match self {
            CdNormalizer::Empty => x.to_vec(),
            CdNormalizer::Gaussian { mean, std } => {
                let d = mean.len();
                (x.iter().enumerate())
                    .map(|(i, &v)| v * std[i % d] + mean[i % d])
                    .collect()
            }
            CdNormalizer::MinMax { min, max } => {
                let d = min.len();
                (x.iter().enumerate())
                    .map(|(i, &v)| {
                        let (range, mask) = range_mask(min[i % d], max[i % d]);
                        (v + 1.0) / 2.0 * mask * range + min[i % d]
                    })
                    .collect()
            }
        }
    }
}

/// `MinMaxNormalizer`'s range (0 taken as 1) and mask (0 where max == min).
fn range_mask(min: f32, max: f32) -> (f32, f32) {
    let range = max - min;
    if range == 0.0 {
        (1.0, 0.0)
    } else {
        (range, 1.0)
    }
}

#[cfg(test)]
// Upstream's printed float32 values, digit for digit.
#[allow(clippy::excessive_precision)]
mod tests {
    use super::*;

    // Statistics and results of upstream's normalizers.py on NumPy float32
    // data (50 rows, seed 0, the last dimension constant), printed by
    // `GaussianNormalizer(X)` / `MinMaxNormalizer(X)` and their
    // normalize / unnormalize of X_TEST.
    const MEAN: [f32; 3] = [1.558708906173706, -2.8939602375030518, 0.25];
    const STD: [f32; 3] = [2.1157195568084717, 0.5008173584938049, 0.0];
    const MIN: [f32; 3] = [-2.96159291267395, -3.7271828651428223, 0.25];
    const MAX: [f32; 3] = [5.766289710998535, -2.0246124267578125, 0.25];
    const X_TEST: [f32; 6] = [0.3, -2.9, 0.25, 1.7, -3.3, 1.0];

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    #[test]
    fn match_upstream_bitwise() {
        let g = CdNormalizer::gaussian(MEAN.to_vec(), STD.to_vec()).unwrap();
        let want = [
            -0.5949318408966064,
            -0.012060001492500305,
            0.0,
            0.06678160279989243,
            -0.8107540607452393,
            0.75,
        ];
        assert_eq!(bits(&g.normalize(&X_TEST)), bits(&want));
        let want = [
            2.193424701690674,
            -4.346330642700195,
            0.5,
            5.155432224273682,
            -4.546657562255859,
            1.25,
        ];
        assert_eq!(bits(&g.unnormalize(&X_TEST)), bits(&want));
        let m = CdNormalizer::min_max(MIN.to_vec(), MAX.to_vec()).unwrap();
        let want = [
            -0.25260382890701294,
            -0.028313040733337402,
            -0.0,
            0.06820714473724365,
            -0.49819064140319824,
            0.0,
        ];
        assert_eq!(bits(&m.normalize(&X_TEST)), bits(&want));
        let want = [
            2.7115304470062256,
            -5.344624996185303,
            0.25,
            8.821048736572266,
            -5.685138702392578,
            0.25,
        ];
        assert_eq!(bits(&m.unnormalize(&X_TEST)), bits(&want));
        assert_eq!(CdNormalizer::Empty.normalize(&X_TEST), X_TEST);
    }

    #[test]
    fn bad_statistics_are_named() {
        let e = CdNormalizer::gaussian(vec![0.0; 2], vec![1.0; 3]).unwrap_err();
        assert!(
            e.to_string().contains("`mean`: has 2 values and std has 3"),
            "{e}"
        );
        let e = CdNormalizer::gaussian(vec![0.0], vec![-1.0]).unwrap_err();
        assert!(e.to_string().contains("cannot be negative"), "{e}");
        let e = CdNormalizer::gaussian(vec![f32::NAN], vec![1.0]).unwrap_err();
        assert!(e.to_string().contains("`mean`: [0] is NaN"), "{e}");
        let e = CdNormalizer::min_max(vec![1.0, 2.0], vec![3.0, 1.0]).unwrap_err();
        assert!(e.to_string().contains("[1] is 2 against max 1"), "{e}");
        let e = CdNormalizer::min_max(vec![-3e38], vec![3e38]).unwrap_err();
        assert!(e.to_string().contains("finite range"), "{e}");
        assert!(CdNormalizer::min_max(vec![], vec![]).is_err());
    }
}
