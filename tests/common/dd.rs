//! Decision Diffuser golden cases (../shared/fixtures/decision_diffuser):
//! the converted model and each case's inputs, expectations and tolerances.

use super::{fixtures, gpu, max_abs_diff, read_floats};
use scoreflow::dd::DecisionDiffuser;
use scoreflow::weights::Tensor;
use std::collections::HashMap;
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

pub struct DdCase {
    pub name: String,
    pub json: serde_json::Value,
    pub input: HashMap<String, Tensor>,
    pub expected: HashMap<String, Tensor>,
}

impl DdCase {
    pub fn load(name: &str) -> Self {
        let dir = dd_dir().join("cases").join(name);
        DdCase {
            name: name.into(),
            json: serde_json::from_str(&std::fs::read_to_string(dir.join("case.json")).unwrap())
                .unwrap(),
            input: read_floats(&dir.join("input.safetensors")),
            expected: read_floats(&dir.join("expected.safetensors")),
        }
    }
    pub fn atol(&self, key: &str) -> f32 {
        self.json["suggested_atol"][key].as_f64().unwrap_or(1e-5) as f32
    }
    /// Max |got - expected| of `key`; records a failure above its tolerance.
    pub fn check(&self, key: &str, got: &[f32], failures: &mut Vec<String>) -> f32 {
        let want = &self.expected[key].data;
        let err = max_abs_diff(got, want);
        let tol = self.atol(key);
        if err.is_nan() || err > tol {
            failures.push(format!("{} {key}: {err:.3e} > {tol:.1e}", self.name));
        }
        err
    }
}
