//! The CleanDiffuser fixture cases (../shared/fixtures/cleandiffuser):
//! loading a case and converting its model as the case's diffusion object
//! builds it.

use super::{fixtures, gpu, max_abs_diff, GoldenCase};
use scoreflow::cd::sde::{NetTime, StepSchedule};
use scoreflow::cd::CleanDiffuser;
use scoreflow::cd::{CdRequest, SdeClass, WarmStart};
use scoreflow::convert::cd::CdOverrides;
use std::path::PathBuf;

pub fn cd_dir() -> PathBuf {
    fixtures().join("cleandiffuser")
}

/// Scratch folder `tag` holding fixture `name`'s state dict and its
/// model.json as `edit` leaves it: a run folder a user would convert.
pub fn edited_fixture(name: &str, tag: &str, edit: impl FnOnce(&mut serde_json::Value)) -> PathBuf {
    let src = cd_dir().join(name);
    let dir = super::scratch(tag);
    std::fs::copy(
        src.join("state_dict.safetensors"),
        dir.join("state_dict.safetensors"),
    )
    .unwrap();
    let mut mj: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("model.json")).unwrap()).unwrap();
    edit(&mut mj);
    std::fs::write(dir.join("model.json"), mj.to_string()).unwrap();
    dir
}

pub type CdCase = GoldenCase;

/// The CleanDiffuser case `name`.
pub fn load_case(name: &str) -> CdCase {
    GoldenCase::load(&cd_dir(), name)
}

impl GoldenCase {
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
            // The case's clip bounds (±value), which its model.json may not record.
            bounds: d["x_max"]["value"].as_f64().map(|v| v as f32),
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

/// Runs each case: every recorded network evaluation (both CFG halves) and
/// the full sampling call with the recorded noise, against upstream.
pub fn run_cases(names: &[String]) {
    assert!(!names.is_empty());
    let mut failures = Vec::new();
    for name in names {
        let case = load_case(name);
        let m = case.model();
        let e = &case.expected;
        let call = &case.json["call"];
        let n = call["n_samples"].as_u64().unwrap() as usize;
        let w = call["w_cfg"].as_f64().unwrap() as f32;
        let cond = &case.input["condition"].data;
        let continuous = !matches!(
            m.cfg.diffusion.class,
            SdeClass::DiscreteDiffusionSDE | SdeClass::Ddpm
        );

        // Every recorded evaluation: rows are [conditional; unconditional]
        // halves (or one of them when w is 1 or 0).
        let s = &e["trace_x"].shape;
        let (calls, rows) = (s[0], s[1]);
        let per: usize = s[2..].iter().product();
        let mut net_err = 0.0f32;
        for j in 0..calls {
            let x = &e["trace_x"].data[j * rows * per..(j + 1) * rows * per];
            let tv = e["trace_t"].data[j * rows];
            let t = if continuous {
                NetTime::Float(tv)
            } else {
                NetTime::Int(tv as i64)
            };
            let mut got = Vec::new();
            let halves: Vec<bool> = if rows == 2 * n {
                vec![true, false]
            } else {
                vec![w != 0.0]
            };
            for (h, &conditional) in halves.iter().enumerate() {
                let xs = &x[h * n * per..(h + 1) * n * per];
                got.extend(
                    m.predict_at(xs, t, conditional.then_some(&cond[..]))
                        .unwrap(),
                );
            }
            let want = &e["trace_out"].data[j * rows * per..(j + 1) * rows * per];
            net_err = net_err.max(max_abs_diff(&got, want));
        }
        if net_err > 1e-5 {
            failures.push(format!("{name}: network {net_err:.2e}"));
        }

        // EDM's call has no schedule, temperature or solver default.
        let schedule = call["sample_step_schedule"]
            .as_str()
            // parse_for: upstream's name fits the process's time family.
            .map(|s| StepSchedule::parse_for(s, m.cfg.diffusion.class).unwrap());
        let warm = case.input.get("warm_start_reference").map(|r| WarmStart {
            reference: &r.data,
            level: call["warm_start_forward_level"].as_f64().unwrap(),
        });
        let out = m
            .sample(&CdRequest {
                condition: cond,
                n,
                // Rectified flow's and legacy DDPM's calls name no solver
                // (each has one: the file's default).
                solver: call["solver"].as_str().map(|s| s.parse().unwrap()),
                steps: Some(call["sample_steps"].as_u64().unwrap() as usize),
                step_schedule: schedule,
                temperature: call["temperature"].as_f64().map(|t| t as f32),
                w_cfg: Some(w),
                // Diffusion-X, or legacy DDPM sample_x's extra steps.
                diffusion_x: call["diffusion_x_sampling_steps"]
                    .as_u64()
                    .or(call["extra_sample_steps"].as_u64())
                    .unwrap_or(0) as usize,
                warm_start: warm,
                prior: case
                    .input
                    .get("fix_mask")
                    .map(|_| &case.input["prior"].data[..]),
                fix_mask: case.input.get("fix_mask").map(|t| &t.data[..]),
                init_noise: Some(&case.input["init_noise"].data),
                step_noise: Some(case.input.get("step_noise").map_or(&[][..], |t| &t.data)),
                // The planner's inverse dynamics (DD): invdyn(obs, x0[:, 1]).
                obs: m.invdyn.as_ref().map(|_| &case.input["obs"].data[..]),
                ..Default::default()
            })
            .unwrap_or_else(|err| panic!("sample {name}: {err}"));
        assert_eq!(out.stats.submits, 1);
        assert_eq!(out.stats.readbacks, 1);
        assert_eq!(
            out.stats.evals,
            case.json["network_calls"].as_u64().unwrap() as usize,
            "{name} evaluations"
        );
        if let Some(beta) = e.get("beta") {
            // Legacy DDPM's f64 beta tables rounded to f32, then f32 alpha and cumprod.
            let (b, a, ab) = scoreflow::cd::sde::legacy_ddpm_tables(
                scoreflow::cd::sde::NoiseSchedule::Cosine,
                beta.data.len(),
            );
            let d = max_abs_diff(&b, &beta.data)
                .max(max_abs_diff(&a, &e["alpha"].data))
                .max(max_abs_diff(&ab, &e["bar_alpha"].data));
            // f64 cos in numpy and Rust may differ in the last bit, which
            // can move a rounded f32 beta by one ulp.
            if d > 6e-8 {
                failures.push(format!("{name}: DDPM tables differ by {d:.2e}"));
            }
        }
        // The times the network saw (a discrete case's schedule_t is its
        // table's continuous t, not what the network gets).
        if let Some(st) = e
            .get("schedule_t")
            .or(e.get("sigmas"))
            .filter(|_| continuous)
        {
            let d = max_abs_diff(&out.schedule_t, &st.data);
            if d > 0.0 {
                failures.push(format!("{name}: schedule_t differs by {d:.2e}"));
            }
        }
        let mut action_err = None;
        if let Some(a) = &out.action {
            let d = max_abs_diff(a, &e["action"].data);
            action_err = Some(d);
            if d > 1e-5 {
                failures.push(format!("{name}: action {d:.2e}"));
            }
        }
        let err = max_abs_diff(&out.x0, &e["x0"].data);
        let amp = case.json["checks"]["x0_change_for_1e-6_input_noise"]
            .as_f64()
            .unwrap_or(0.0);
        // 1e-5, or five times the case's own response to 1e-6 input noise
        // where that is larger: a float32 engine's per-evaluation rounding
        // (about 2e-6 here) goes through every step and the CFG weights.
        // dd_cosine_small_ddim10_w1.5 (10 steps at w = 1.5, response 5.1e-6)
        // measured 1.6e-5 on lavapipe Vulkan and 2.15e-5 on GL's portable
        // kernels with ddim in upstream's operation order (1.3e-5 and 2.0e-5
        // with the folded order, which is 10x further off upstream elsewhere).
        let tol = (5.0 * amp as f32).max(1e-5);
        println!(
            "{name}: x0 max abs {err:.2e} (tol {tol:.1e}), network {net_err:.2e}{}",
            action_err.map_or(String::new(), |d| format!(", action {d:.2e}"))
        );
        if err > tol {
            failures.push(format!("{name}: x0 {err:.2e} > {tol:.1e}"));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
