//! The CleanDiffuser fixture cases (../shared/fixtures/cleandiffuser):
//! loading a case and converting its model as the case's diffusion object
//! builds it.

use super::{fixtures, gpu, read_floats};
use scoreflow::cd::CleanDiffuser;
use scoreflow::convert::cd::CdOverrides;
use scoreflow::weights::Tensor;
use std::collections::HashMap;
use std::path::PathBuf;

pub fn cd_dir() -> PathBuf {
    fixtures().join("cleandiffuser")
}

pub struct CdCase {
    pub name: String,
    pub json: serde_json::Value,
    pub input: HashMap<String, Tensor>,
    pub expected: HashMap<String, Tensor>,
}

impl CdCase {
    pub fn load(name: &str) -> Self {
        let dir = cd_dir().join("cases").join(name);
        CdCase {
            name: name.into(),
            json: serde_json::from_str(&std::fs::read_to_string(dir.join("case.json")).unwrap())
                .unwrap(),
            input: read_floats(&dir.join("input.safetensors")),
            expected: read_floats(&dir.join("expected.safetensors")),
        }
    }

    /// The model as this case's diffusion object builds it (a case may sample
    /// the checkpoint through another class).
    pub fn model(&self) -> CleanDiffuser {
        let d = &self.json["diffusion"];
        let kw = &d["kwargs"];
        let o = CdOverrides {
            class: d["class"].as_str().map(String::from),
            diffusion_steps: kw["diffusion_steps"].as_u64().map(|v| v as usize),
            noise_schedule: kw["noise_schedule"].as_str().map(String::from),
            predict_noise: kw["predict_noise"].as_bool(),
            ..Default::default()
        };
        let dir = cd_dir().join(self.json["model"].as_str().unwrap());
        let (meta, tensors) = scoreflow::convert::convert_cleandiffuser(&dir, &o)
            .unwrap_or_else(|e| panic!("convert {}: {e}", self.name));
        let bytes = scoreflow::weights::model_bytes(&meta, &tensors).unwrap();
        let file = scoreflow::weights::ModelFile::from_bytes(dir, &bytes).unwrap();
        CleanDiffuser::from_file(gpu(), &file).unwrap_or_else(|e| panic!("load {}: {e}", self.name))
    }
}

/// The case names starting with `prefix`, sorted.
pub fn cd_cases(prefix: &str) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(cd_dir().join("cases"))
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| n.starts_with(prefix))
        .collect();
    v.sort();
    v
}
