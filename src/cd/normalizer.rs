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
    /// `utils/normalizers.MinMaxNormalizer`: `2 (x - min) / range - 1` to
    /// [-1, 1], times a mask that zeroes dimensions whose max equals their
    /// min (the D4RL kitchen dataset's).
    MinMax { min: Vec<f32>, max: Vec<f32> },
    /// `dataset/dataset_utils.MinMaxNormalizer` (the PushT, block push and
    /// robomimic datasets'): the same, but a zero range is taken as 1 with
    /// no mask, so a constant dimension maps to `2 (x - min) - 1`.
    MinMaxUnmasked { min: Vec<f32>, max: Vec<f32> },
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

/// What both min-max kinds need of their statistics.
fn check_min_max(min: &[f32], max: &[f32]) -> Result<()> {
    same_len(("min", min), ("max", max))?;
    finite_stat("min", min)?;
    finite_stat("max", max)?;
    if let Some(i) = (0..min.len()).find(|&i| min[i] > max[i] || !(max[i] - min[i]).is_finite()) {
        return Err(Error::option(
            "min",
            format!(
                "[{i}] is {} against max {}: expected min <= max with a finite range",
                show(min[i]),
                show(max[i])
            ),
        ));
    }
    Ok(())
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

    /// [`Self::MinMax`] (utils' masked `MinMaxNormalizer`) from the
    /// per-dimension `min` and `max`.
    pub fn min_max(min: Vec<f32>, max: Vec<f32>) -> Result<Self> {
        check_min_max(&min, &max)?;
        Ok(CdNormalizer::MinMax { min, max })
    }

    /// [`Self::MinMaxUnmasked`] (dataset_utils' `MinMaxNormalizer`) from the
    /// per-dimension `min` and `max`.
    pub fn min_max_unmasked(min: Vec<f32>, max: Vec<f32>) -> Result<Self> {
        check_min_max(&min, &max)?;
        Ok(CdNormalizer::MinMaxUnmasked { min, max })
    }

    /// Values per dimension group (the last axis), or None for `Empty`.
    pub fn dim(&self) -> Option<usize> {
        match self {
            CdNormalizer::Empty => None,
            CdNormalizer::Gaussian { mean, .. } => Some(mean.len()),
            CdNormalizer::MinMax { min, .. } | CdNormalizer::MinMaxUnmasked { min, .. } => {
                Some(min.len())
            }
        }
    }

    /// `Ok` when `x` (input `name`) holds whole rows of [`Self::dim`] values.
    fn check_rows(&self, name: &str, x: &[f32]) -> Result<()> {
        match self.dim() {
            Some(d) if !x.len().is_multiple_of(d) => Err(Error::input(
                name,
                format!(
                    "has {} values: expected whole rows of the normaliser's {d}",
                    x.len()
                ),
            )),
            _ => Ok(()),
        }
    }

    /// Whether a constant dimension maps to 0 ([`Self::MinMax`]).
    fn masks_zero_range(&self) -> bool {
        matches!(self, CdNormalizer::MinMax { .. })
    }

    /// `normalize`: `x` must hold whole rows of [`Self::dim`] values.
    pub fn normalize(&self, x: &[f32]) -> Result<Vec<f32>> {
        self.check_rows("x", x)?;
        Ok(match self {
            CdNormalizer::Empty => x.to_vec(),
            CdNormalizer::Gaussian { mean, std } => {
                let d = mean.len();
                (x.iter().enumerate())
                    .map(|(i, &v)| (v - mean[i % d]) / std[i % d])
                    .collect()
            }
            CdNormalizer::MinMax { min, max } | CdNormalizer::MinMaxUnmasked { min, max } => {
                let (d, masked) = (min.len(), self.masks_zero_range());
                (x.iter().enumerate())
                    .map(|(i, &v)| {
                        let (range, mask) = range_mask(min[i % d], max[i % d], masked);
                        ((v - min[i % d]) / range * 2.0 - 1.0) * mask
                    })
                    .collect()
            }
        })
    }

    /// `unnormalize`, the inverse of [`Self::normalize`] (a masked
    /// dimension comes back as its min).
    pub fn unnormalize(&self, x: &[f32]) -> Result<Vec<f32>> {
        self.check_rows("x", x)?;
        Ok(match self {
            CdNormalizer::Empty => x.to_vec(),
            CdNormalizer::Gaussian { mean, std } => {
                let d = mean.len();
                (x.iter().enumerate())
                    .map(|(i, &v)| v * std[i % d] + mean[i % d])
                    .collect()
            }
            CdNormalizer::MinMax { min, max } | CdNormalizer::MinMaxUnmasked { min, max } => {
                let (d, masked) = (min.len(), self.masks_zero_range());
                (x.iter().enumerate())
                    .map(|(i, &v)| {
                        let (range, mask) = range_mask(min[i % d], max[i % d], masked);
                        (v + 1.0) / 2.0 * mask * range + min[i % d]
                    })
                    .collect()
            }
        })
    }
}

impl CdNormalizer {
    /// The normaliser of `side` (e.g. `obs` or `action`) in a statistics
    /// file: JSON (`{"obs_mean": [...], "obs_std": [...], "action_min":
    /// [...], "action_max": [...]}`) or safetensors of 1-D tensors, names
    /// optionally prefixed `normalizer.`. `{side}_mean` + `_std` is a
    /// Gaussian, `_min` + `_max` a min-max; neither is [`Self::Empty`]
    /// (upstream's D4RL pipelines leave actions as they are).
    pub fn from_file(path: impl AsRef<std::path::Path>, side: &str) -> Result<Self> {
        let path = path.as_ref();
        let bad = |reason: String| Error::Checkpoint {
            path: path.to_path_buf(),
            reason,
        };
        let mut stats = std::collections::BTreeMap::new();
        let mut put = |k: &str, data: Vec<f32>| -> Result<()> {
            let short = k.trim_start_matches("normalizer.");
            if stats.insert(short.to_string(), data).is_some() {
                return Err(bad(format!(
                    "`{short}` is given twice (with and without the `normalizer.` prefix)"
                )));
            }
            Ok(())
        };
        match crate::weights::read_stats_file(path)? {
            crate::weights::StatsFile::Tensors(t) => {
                for (k, v) in t {
                    if v.shape.len() != 1 {
                        return Err(bad(format!(
                            "`{k}` has shape {:?}: expected a 1-D tensor (one value per \
                             dimension)",
                            v.shape
                        )));
                    }
                    put(&k, v.data)?;
                }
            }
            crate::weights::StatsFile::Json(bytes) => {
                let v: serde_json::Value = serde_json::from_slice(&bytes)
                    .map_err(|e| bad(format!("not valid JSON: {e}")))?;
                let obj = v.as_object().ok_or_else(|| {
                    bad("expected a JSON object of statistics (obs_mean: [...], ...)".into())
                })?;
                for (k, v) in obj {
                    let nums = v
                        .as_array()
                        .and_then(|a| a.iter().map(|x| x.as_f64()).collect::<Option<Vec<f64>>>());
                    match nums {
                        Some(n) => {
                            if let Some(x) = n.iter().find(|x| x.abs() > f32::MAX as f64) {
                                return Err(bad(format!(
                                    "`{k}` holds {x:e}: expected values within float32 range"
                                )));
                            }
                            put(k, n.iter().map(|&x| x as f32).collect())?;
                        }
                        None if is_stat_name(k) => {
                            return Err(bad(format!("`{k}` is {v}: expected a list of numbers")));
                        }
                        None => {}
                    }
                }
            }
        }
        // A statistic of a side no model has (`observation_mean`) is a typo,
        // not a note to skip.
        if let Some(k) = stats
            .keys()
            .find(|k| is_stat_name(k) && !Self::is_known_stat(k))
        {
            return Err(bad(format!(
                "`{k}`: expected statistics named obs_ or action_ + mean, std, min, max or \
                 zero_range"
            )));
        }
        Self::from_stats(side, &stats).map_err(|e| match e {
            Error::BadOption { name, reason } => bad(format!("`{name}` {reason}")),
            other => other,
        })
    }

    fn names(side: &str) -> [String; 4] {
        ["mean", "std", "min", "max"].map(|s| format!("{side}_{s}"))
    }

    /// The statistic that picks a min-max kind ([`Self::from_stats`]).
    fn zero_range_name(side: &str) -> String {
        format!("{side}_zero_range")
    }

    /// [`Self::from_file`]'s rule on statistics already read (names as there).
    pub fn from_stats(
        side: &str,
        stats: &std::collections::BTreeMap<String, Vec<f32>>,
    ) -> Result<Self> {
        let get = |name: &str| {
            (stats.get(name))
                .or_else(|| stats.get(&format!("normalizer.{name}")))
                .cloned()
        };
        let [mean, std, min, max] = Self::names(side).map(|n| get(&n));
        // Which MinMaxNormalizer: [0] utils' (masked), [1] dataset_utils'.
        let zero_name = Self::zero_range_name(side);
        let zero_range = get(&zero_name);
        let unmasked = match zero_range.as_deref() {
            None | Some([0.0]) => false,
            Some([1.0]) => true,
            Some(v) => {
                return Err(Error::option(
                    &zero_name,
                    format!(
                        "is {v:?}: expected [0] (utils' MinMaxNormalizer: a constant dimension \
                         maps to 0) or [1] (dataset_utils': it maps to 2 (x - min) - 1)"
                    ),
                ))
            }
        };
        if zero_range.is_some() && min.is_none() {
            return Err(Error::option(
                &zero_name,
                format!("is given without {side}_min and {side}_max: it picks a min-max kind"),
            ));
        }
        let both = |a: &Option<Vec<f32>>, b: &Option<Vec<f32>>| a.is_some() && b.is_some();
        let named = |n: &str| format!("{side}_{n}");
        match (both(&mean, &std), both(&min, &max)) {
            (true, true) => Err(Error::option(
                &named("mean"),
                format!("and {side}_min are both given: expected one normaliser kind per side"),
            )),
            (true, false) => {
                CdNormalizer::gaussian(mean.unwrap(), std.unwrap()).map_err(|e| sided(side, e))
            }
            (false, true) if unmasked => CdNormalizer::min_max_unmasked(min.unwrap(), max.unwrap())
                .map_err(|e| sided(side, e)),
            (false, true) => {
                CdNormalizer::min_max(min.unwrap(), max.unwrap()).map_err(|e| sided(side, e))
            }
            (false, false) => match [("mean", &mean), ("std", &std), ("min", &min), ("max", &max)]
                .iter()
                .find(|(_, v)| v.is_some())
            {
                Some((n, _)) => Err(Error::option(
                    &named(n),
                    format!(
                        "is given without its pair: expected {side}_mean with {side}_std, or \
                         {side}_min with {side}_max"
                    ),
                )),
                None => Ok(CdNormalizer::Empty),
            },
        }
    }
}

/// The two sides a CleanDiffuser model file may carry, as tensors
/// `normalizer.{side}_{mean,std,min,max}`.
pub const SIDES: [&str; 2] = ["obs", "action"];

impl CdNormalizer {
    /// This normaliser of `side` as model-file tensors (none for `Empty`).
    pub fn tensors(&self, side: &str) -> Vec<(String, Vec<f32>)> {
        let (a, b, x, y) = match self {
            CdNormalizer::Empty => return Vec::new(),
            CdNormalizer::Gaussian { mean, std } => ("mean", "std", mean, std),
            CdNormalizer::MinMax { min, max } | CdNormalizer::MinMaxUnmasked { min, max } => {
                ("min", "max", min, max)
            }
        };
        let mut t = vec![
            (format!("normalizer.{side}_{a}"), x.clone()),
            (format!("normalizer.{side}_{b}"), y.clone()),
        ];
        if matches!(self, CdNormalizer::MinMaxUnmasked { .. }) {
            t.push((
                format!("normalizer.{}", Self::zero_range_name(side)),
                vec![1.0],
            ));
        }
        t
    }

    /// Whether `name` is one of the tensors [`Self::tensors`] writes.
    pub fn is_tensor_name(name: &str) -> bool {
        name.strip_prefix("normalizer.")
            .is_some_and(Self::is_known_stat)
    }

    /// Whether `short` (no `normalizer.` prefix) is a statistic of one of
    /// [`SIDES`].
    fn is_known_stat(short: &str) -> bool {
        SIDES.iter().any(|side| {
            Self::names(side).iter().any(|n| n == short) || short == Self::zero_range_name(side)
        })
    }
}

/// Whether `name` reads as a statistic (`*_mean`, `_std`, `_min`, `_max`,
/// `_zero_range`): a misspelt side or a non-list value is then an error,
/// not a silently different normaliser.
fn is_stat_name(name: &str) -> bool {
    let short = name.trim_start_matches("normalizer.");
    ["_mean", "_std", "_min", "_max", "_zero_range"]
        .iter()
        .any(|s| short.ends_with(s) && short.len() > s.len())
}

/// A constructor's error on statistic `mean` (...) renamed `{side}_mean`.
fn sided(side: &str, e: Error) -> Error {
    match e {
        Error::BadOption { name, reason } => Error::option(&format!("{side}_{name}"), reason),
        other => other,
    }
}

/// `MinMaxNormalizer`'s range (0 taken as 1) and mask: 0 where max == min
/// for utils' (`masked`), else 1 (times 1 is exact: dataset_utils' bits).
fn range_mask(min: f32, max: f32, masked: bool) -> (f32, f32) {
    let range = max - min;
    if range == 0.0 {
        (1.0, if masked { 0.0 } else { 1.0 })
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
        assert_eq!(bits(&g.normalize(&X_TEST).unwrap()), bits(&want));
        let want = [
            2.193424701690674,
            -4.346330642700195,
            0.5,
            5.155432224273682,
            -4.546657562255859,
            1.25,
        ];
        assert_eq!(bits(&g.unnormalize(&X_TEST).unwrap()), bits(&want));
        let m = CdNormalizer::min_max(MIN.to_vec(), MAX.to_vec()).unwrap();
        let want = [
            -0.25260382890701294,
            -0.028313040733337402,
            -0.0,
            0.06820714473724365,
            -0.49819064140319824,
            0.0,
        ];
        assert_eq!(bits(&m.normalize(&X_TEST).unwrap()), bits(&want));
        let want = [
            2.7115304470062256,
            -5.344624996185303,
            0.25,
            8.821048736572266,
            -5.685138702392578,
            0.25,
        ];
        assert_eq!(bits(&m.unnormalize(&X_TEST).unwrap()), bits(&want));
        assert_eq!(CdNormalizer::Empty.normalize(&X_TEST).unwrap(), X_TEST);
        // dataset_utils' MinMaxNormalizer (upstream's class on the same data,
        // MIN and MAX stacked): the constant dimension is not masked.
        let u = CdNormalizer::min_max_unmasked(MIN.to_vec(), MAX.to_vec()).unwrap();
        let want = [
            -0.25260382890701294,
            -0.028313040733337402,
            -1.0,
            0.06820714473724365,
            -0.49819064140319824,
            0.5,
        ];
        assert_eq!(bits(&u.normalize(&X_TEST).unwrap()), bits(&want));
        let want = [
            2.7115304470062256,
            -5.344624996185303,
            0.875,
            8.821048736572266,
            -5.685138702392578,
            1.25,
        ];
        assert_eq!(bits(&u.unnormalize(&X_TEST).unwrap()), bits(&want));
        // It survives a model file's tensors; a bad kind is named.
        let stats: std::collections::BTreeMap<String, Vec<f32>> = u
            .tensors("action")
            .into_iter()
            .chain(m.tensors("obs"))
            .collect();
        assert_eq!(CdNormalizer::from_stats("action", &stats).unwrap(), u);
        assert_eq!(CdNormalizer::from_stats("obs", &stats).unwrap(), m);
        let mut bad = stats.clone();
        bad.insert("normalizer.obs_zero_range".into(), vec![2.0]);
        let e = CdNormalizer::from_stats("obs", &bad)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("obs_zero_range") && e.contains("expected [0]"),
            "{e}"
        );
        // Part of a row is an error, not values wrapped onto the wrong dims.
        for e in [m.normalize(&X_TEST[..5]), m.unnormalize(&X_TEST[..4])] {
            assert!(format!("{}", e.unwrap_err()).contains("whole rows"));
        }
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

    #[test]
    fn statistics_files_pick_each_sides_kind() {
        let dir = std::env::temp_dir().join(format!("scoreflow-cdnorm-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("stats.json");
        std::fs::write(
            &path,
            r#"{"obs_mean": [1, 2], "obs_std": [0.5, 0], "action_min": [-1], "action_max": [3],
                "note": "exported from the pipeline"}"#,
        )
        .unwrap();
        let obs = CdNormalizer::from_file(&path, "obs").unwrap();
        assert_eq!(
            obs,
            CdNormalizer::gaussian(vec![1.0, 2.0], vec![0.5, 0.0]).unwrap()
        );
        let act = CdNormalizer::from_file(&path, "action").unwrap();
        assert_eq!(act, CdNormalizer::min_max(vec![-1.0], vec![3.0]).unwrap());
        assert_eq!(
            CdNormalizer::from_file(&path, "goal").unwrap(),
            CdNormalizer::Empty
        );
        for (text, want) in [
            (
                r#"{"obs_mean": [1]}"#,
                "`obs_mean` is given without its pair",
            ),
            (
                r#"{"obs_mean": [1], "obs_std": [1], "obs_min": [0], "obs_max": [1]}"#,
                "both given",
            ),
            (
                r#"{"obs_min": [2], "obs_max": [1]}"#,
                "`obs_min` [0] is 2 against max 1",
            ),
            (
                r#"{"obs_mean": "x", "obs_std": [1]}"#,
                "expected a list of numbers",
            ),
            ("[1]", "expected a JSON object"),
            (
                r#"{"observation_mean": [1], "observation_std": [1]}"#,
                "`observation_mean`: expected statistics named obs_ or action_",
            ),
            (
                r#"{"obs_min": [0], "normalizer.obs_min": [1], "obs_max": [2]}"#,
                "`obs_min` is given twice",
            ),
            (r#"{"obs_min": [0], "obs_max": [1e39]}"#, "holds 1e39"),
            // A min-max kind that is not a one-element list, or misspelt,
            // would silently give the other normaliser.
            (
                r#"{"obs_min": [0], "obs_max": [1], "obs_zero_range": 1}"#,
                "`obs_zero_range` is 1: expected a list of numbers",
            ),
            (
                r#"{"obs_min": [0], "obs_max": [1], "observations_zero_range": [1]}"#,
                "`observations_zero_range`: expected statistics named",
            ),
            (
                r#"{"obs_min": [0], "obs_max": [1], "obs_zero_range": [0.5]}"#,
                "expected [0]",
            ),
        ] {
            std::fs::write(&path, text).unwrap();
            let e = CdNormalizer::from_file(&path, "obs")
                .unwrap_err()
                .to_string();
            assert!(e.contains(want) && e.contains("stats.json"), "{text}: {e}");
        }
        // safetensors whose header length begins with the byte `{` (123):
        // read as safetensors, not JSON; a 2-D statistic is refused.
        let st = |shape: &str| {
            let mut header = format!(
                r#"{{"obs_min":{{"dtype":"F32","shape":{shape},"data_offsets":[0,8]}},"obs_max":{{"dtype":"F32","shape":[2],"data_offsets":[8,16]}}}}"#
            );
            assert!(header.len() <= 123);
            header.push_str(&" ".repeat(123 - header.len()));
            let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
            bytes.extend(header.as_bytes());
            for v in [0.0f32, 1.0, 2.0, 3.0] {
                bytes.extend(v.to_le_bytes());
            }
            bytes
        };
        let stp = dir.join("stats.st");
        std::fs::write(&stp, st("[2]")).unwrap();
        assert_eq!(std::fs::read(&stp).unwrap()[0], b'{');
        let n = CdNormalizer::from_file(&stp, "obs").unwrap();
        assert_eq!(
            n,
            CdNormalizer::min_max(vec![0.0, 1.0], vec![2.0, 3.0]).unwrap()
        );
        std::fs::write(&stp, st("[1,2]")).unwrap();
        let e = CdNormalizer::from_file(&stp, "obs")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("`obs_min` has shape [1, 2]: expected a 1-D tensor"),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
