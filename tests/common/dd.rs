//! Decision Diffuser golden cases (../shared/fixtures/decision_diffuser):
//! the converted model and each case's inputs, expectations and tolerances.

use super::{fixtures, gpu, max_abs_diff, GoldenCase};
use scoreflow::dd::DecisionDiffuser;
use std::path::PathBuf;

pub fn dd_dir() -> PathBuf {
    fixtures().join("decision_diffuser")
}

pub fn model(name: &str) -> DecisionDiffuser {
    let dir = dd_dir().join(name);
    let (meta, tensors) = scoreflow::convert::convert_dd(&dir, &Default::default())
        .unwrap_or_else(|e| panic!("convert {name}: {e}"));
    let bytes = scoreflow::weights::model_bytes(&meta, &tensors).unwrap();
    let file = scoreflow::weights::ModelFile::from_bytes(dir, &bytes).unwrap();
    DecisionDiffuser::from_file(gpu(), &file).unwrap_or_else(|e| panic!("load {name}: {e}"))
}

pub type DdCase = GoldenCase;

/// The Decision Diffuser case `name`.
pub fn load_case(name: &str) -> DdCase {
    GoldenCase::load(&dd_dir(), name)
}

impl GoldenCase {
    pub fn atol(&self, key: &str) -> f32 {
        self.json["suggested_atol"][key].as_f64().unwrap_or(1e-5) as f32
    }
    /// Max |got - expected| of `key`; records a failure above its tolerance.
    pub fn check(&self, key: &str, got: &[f32], failures: &mut Vec<String>) -> f32 {
        let want = &self.expected[key].data;
        let err = max_abs_diff(got, want);
        let tol = self.atol(key);
        if err > tol {
            failures.push(format!("{} {key}: {err:.3e} > {tol:.1e}", self.name));
        }
        err
    }
}
